"""The default text embedder (MiniLM, in numpy): the same sentence vectors as the BERT of
torch's own attention and GELU, and under concurrent use (one instance serves every search
thread of the server) exactly what one thread gives."""

from __future__ import annotations

import os
import threading

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from insitu.models.text_minilm import MiniLMText


def _texts(worker: int, n: int) -> list[str]:
    # Lengths differ within and across threads: padding to the longest is per call.
    return [f"object {worker}-{i} " + "with many words " * ((i * 7 + worker) % 9) for i in range(n)]


@pytest.fixture(scope="module")
def model() -> MiniLMText:
    return MiniLMText()


def _torch_sentence_vectors(model: MiniLMText, texts: list[str]) -> np.ndarray:
    """A reference in torch's ops (scaled_dot_product_attention, exact GELU, layer_norm) on
    the same weights, padded batch and mean pooling as sentence-transformers."""
    p = {k: torch.from_numpy(np.array(v)) for k, v in model.model.p.items()}  # (maps: read-only)
    heads, eps = model.model.heads, model.model.eps
    tokens = [e.ids for e in model.tokenizer.encode_batch(texts)]
    width = max(map(len, tokens))
    ids = torch.zeros(len(texts), width, dtype=torch.long)
    mask = torch.zeros(len(texts), width, dtype=torch.bool)
    for row, t in enumerate(tokens):
        ids[row, : len(t)] = torch.tensor(t)
        mask[row, : len(t)] = True

    def lin(x, key):
        return F.linear(x, p[key + ".weight"], p[key + ".bias"])

    def ln(x, key):
        return F.layer_norm(x, x.shape[-1:], p[key + ".weight"], p[key + ".bias"], eps)

    e = "embeddings."
    x = p[e + "word_embeddings.weight"][ids] + p[e + "position_embeddings.weight"][:width]
    x = ln(x + p[e + "token_type_embeddings.weight"][0], e + "LayerNorm")
    n = len(texts)
    for i in range(model.model.layers):
        pre = f"encoder.layer.{i}."
        q, k, v = (
            lin(x, pre + f"attention.self.{name}").view(n, width, heads, -1).transpose(1, 2)
            for name in ("query", "key", "value")
        )
        ctx = F.scaled_dot_product_attention(q, k, v, attn_mask=mask[:, None, None, :])
        ctx = ctx.transpose(1, 2).reshape(n, width, -1)
        x = ln(lin(ctx, pre + "attention.output.dense") + x, pre + "attention.output.LayerNorm")
        h = F.gelu(lin(x, pre + "intermediate.dense"))
        x = ln(lin(h, pre + "output.dense") + x, pre + "output.LayerNorm")
    m = mask.unsqueeze(-1).float()
    return F.normalize((x * m).sum(1) / m.sum(1), dim=-1).numpy()


def test_numpy_bert_matches_torch_ops(model):
    texts = ["a chair", "things that might be dangerous to babies", "x", *_texts(0, 6)]
    got = model.encode(texts)
    assert got.dtype == np.float32 and got.shape == (len(texts), 384)
    np.testing.assert_allclose(got, _torch_sentence_vectors(model, texts), atol=2e-6)


def test_concurrent_encodes_of_new_texts_match_one_thread(model):
    n_threads, per_thread = 4, 40
    batches = [_texts(w, per_thread) for w in range(n_threads)]
    expected = [model.encode(b) for b in batches]
    results: dict[int, list[np.ndarray]] = {w: [] for w in range(n_threads)}
    errors: list[BaseException] = []
    start = threading.Barrier(n_threads)

    def work(w: int) -> None:
        try:
            start.wait()
            for i in range(0, per_thread, 2):  # small calls, as searches make them
                results[w].append(model.encode(batches[w][i : i + 2]))
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(w,)) for w in range(n_threads)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    for w in range(n_threads):
        np.testing.assert_allclose(np.concatenate(results[w]), expected[w], atol=1e-5)


def test_batched_and_single_encodes_agree(model):
    texts = ["a chair", "things that might be dangerous to babies", "x"]
    single = np.concatenate([model.encode([t]) for t in texts])
    np.testing.assert_allclose(model.encode(texts), single, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(single, axis=1), np.ones(3), atol=1e-5)


def test_weights_are_mapped_not_read(model, tmp_path):
    """The model's tensors are memory maps of its file, equal to what the safetensors
    package reads; a file that is not safetensors is a clear error."""
    from safetensors.numpy import load_file

    from insitu.models.base import WeightsNotFound
    from insitu.models.text_minilm import map_safetensors

    mapped = map_safetensors(model.weights_file)
    read = load_file(str(model.weights_file))
    assert set(mapped) == set(read)
    for key, value in read.items():
        assert mapped[key].dtype == value.dtype and np.array_equal(mapped[key], value), key
    word = mapped["embeddings.word_embeddings.weight"]
    assert isinstance(word.base, np.memmap) or isinstance(word, np.memmap)
    bad = tmp_path / "model.safetensors"
    bad.write_bytes(b"\x05\x00\x00\x00\x00\x00\x00\x00{oops")
    with pytest.raises(WeightsNotFound, match="not a readable safetensors file"):
        map_safetensors(bad)
    header = b'{"w": {"dtype": "F32", "shape": [4], "data_offsets": [0, 8]}}'
    bad.write_bytes(len(header).to_bytes(8, "little") + header + bytes(8))
    with pytest.raises(WeightsNotFound, match="tensor 'w' cannot be read"):
        map_safetensors(bad)


def _resident_kb(model: MiniLMText) -> int:
    """Resident KiB of this model's memory map of its weights file."""
    address = next(iter(model.model.p.values())).ctypes.data
    inside = False
    with open("/proc/self/smaps") as f:
        for line in f:
            head = line.split()
            if head and "-" in head[0] and len(head) >= 5:
                lo, hi = (int(x, 16) for x in head[0].split("-"))
                inside = lo <= address < hi
            elif inside and line.startswith("Rss:"):
                return int(head[1])
    raise AssertionError("the weights are not a mapping of this process")


@pytest.mark.skipif(not os.path.exists("/proc/self/smaps"), reason="needs Linux /proc")
def test_released_weights_read_back_the_same_vectors():
    """Processing embeds its class names, then fuses for minutes without a text: the text
    model's weight pages go back for that stretch (45-70 MB), and a later text reads them
    back and embeds to the same vector."""
    model = MiniLMText()
    assert model.release_weights() is False  # nothing loaded yet: nothing to release
    before = model.encode([f"a photo of thing number {i}" for i in range(20)])
    assert _resident_kb(model) > 20_000  # the layers' weights were read
    assert model.release_weights() is True
    assert _resident_kb(model) < 2_000
    np.testing.assert_array_equal(
        model.encode([f"a photo of thing number {i}" for i in range(20)]), before
    )
    assert _resident_kb(model) > 20_000  # read back for the new texts
