"""The default text embedder (MiniLM) under concurrent use: one instance serves every search
thread of the server, so encoding new texts from several threads at once must give exactly
what one thread gives."""

from __future__ import annotations

import threading

import torch

from insitu.models.text_minilm import MiniLMText


def _texts(worker: int, n: int) -> list[str]:
    # Lengths differ within and across threads: padding to the longest is per call.
    return [f"object {worker}-{i} " + "with many words " * ((i * 7 + worker) % 9) for i in range(n)]


def test_concurrent_encodes_of_new_texts_match_one_thread():
    model = MiniLMText()
    n_threads, per_thread = 4, 40
    batches = [_texts(w, per_thread) for w in range(n_threads)]
    expected = [model.encode(b) for b in batches]
    results: dict[int, list[torch.Tensor]] = {w: [] for w in range(n_threads)}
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
        got = torch.cat(results[w])
        assert torch.allclose(got, expected[w], atol=1e-5), w


def test_batched_and_single_encodes_agree():
    model = MiniLMText()
    texts = ["a chair", "things that might be dangerous to babies", "x"]
    single = torch.cat([model.encode([t]) for t in texts])
    assert torch.allclose(model.encode(texts), single, atol=1e-5)
    assert torch.allclose(single.norm(dim=1), torch.ones(3), atol=1e-5)
