"""The feature cache: a second pass over the same frames does no model calls."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from encoder_fakes import FakeEncoder, random_rgb

from insitu import __version__
from insitu.models import CachedEncoder, FeatureCache, default_cache_dir, frame_hash
from insitu.models.cache import TextMemo, encoder_key


@pytest.fixture
def frames() -> list[np.ndarray]:
    return [random_rgb(48, 64, seed=s) for s in range(4)]


class TestCachedEncoder:
    def test_second_pass_does_no_model_calls(self, tmp_path, frames):
        fake = FakeEncoder()
        first = [CachedEncoder(fake, tmp_path).encode_image_dense(f) for f in frames]
        assert fake.image_calls == 4
        again = CachedEncoder(fake, tmp_path)  # a new process would build a new wrapper
        second = [again.encode_image_dense(f) for f in frames]
        assert fake.image_calls == 4
        assert again.cache.stats.hits == 4 and again.cache.stats.misses == 0
        for a, b in zip(first, second, strict=True):
            assert torch.equal(a.features, b.features)  # identical, miss or hit
            assert torch.equal(a.x, b.x) and torch.equal(a.y, b.y) and a.image_hw == b.image_hw

    def test_values_are_fp16_of_the_model_output(self, tmp_path, frames):
        fake = FakeEncoder()
        ref = fake.encode_image_dense(frames[0]).features
        got = CachedEncoder(fake, tmp_path).encode_image_dense(frames[0]).features
        assert torch.allclose(got, ref, atol=1e-3) and got.dtype == torch.float32

    def test_encoders_do_not_share_entries(self, tmp_path, frames):
        a, b = FakeEncoder("fake-a"), FakeEncoder("fake-b")
        CachedEncoder(a, tmp_path).encode_image_dense(frames[0])
        CachedEncoder(b, tmp_path).encode_image_dense(frames[0])
        assert a.image_calls == b.image_calls == 1
        assert len(list(tmp_path.iterdir())) == 2

    def test_changed_frame_is_re_encoded(self, tmp_path, frames):
        fake = FakeEncoder()
        enc = CachedEncoder(fake, tmp_path)
        enc.encode_image_dense(frames[0])
        edited = frames[0].copy()
        edited[0, 0, 0] ^= 1
        enc.encode_image_dense(edited)
        assert fake.image_calls == 2

    def test_corrupt_entry_is_recomputed(self, tmp_path, frames):
        fake = FakeEncoder()
        enc = CachedEncoder(fake, tmp_path)
        enc.encode_image_dense(frames[0])
        path = enc.cache._path(frame_hash(frames[0]))
        path.write_bytes(b"not an npz")
        enc.encode_image_dense(frames[0])
        assert fake.image_calls == 2

    def test_files_are_plain_npz(self, tmp_path, frames):
        enc = CachedEncoder(FakeEncoder(), tmp_path)
        enc.encode_image_dense(frames[0])
        (path,) = tmp_path.glob("*/*/*.npz")
        with np.load(path, allow_pickle=False) as z:
            assert z["features"].dtype == np.float16 and z["features"].shape == (6, 8, 16)
            assert z["x"].shape == (8,) and z["y"].shape == (6,) and list(z["image_hw"]) == [48, 64]
        assert not list(tmp_path.glob("*/*/.*tmp*"))  # written atomically
        assert (path.parent.parent / "encoder.json").is_file()

    def test_texts_are_memoised(self, tmp_path):
        fake = FakeEncoder()
        enc = CachedEncoder(fake, tmp_path)
        a = enc.encode_text(["a", "b"])
        b = enc.encode_text(["b", "a"])
        assert fake.text_calls == 1 and np.array_equal(a[0], b[1])
        assert enc.encode_text([]).shape == (0, 16)

    def test_passes_extras_through(self, tmp_path):
        fake = FakeEncoder()
        fake.zero_shot_temperature = 0.2
        enc = CachedEncoder(fake, tmp_path)
        assert enc.zero_shot_temperature == 0.2 and enc.name == "fake" and enc.dim == 16


def test_encoder_key_prefers_cache_key():
    fake = FakeEncoder()
    assert encoder_key(fake) == f"fake|insitu={__version__}"
    fake.cache_key = "fake?mode=dense"
    assert encoder_key(fake) == f"fake?mode=dense|insitu={__version__}"


def test_replaced_weights_are_a_new_key(tmp_path, frames):
    """Maps computed with other weights (a re-downloaded or swapped checkpoint at the same
    path) are never read back."""
    weights = tmp_path / "model.safetensors"
    weights.write_bytes(b"first")
    fake = FakeEncoder()
    fake.weights_files = (str(weights),)
    CachedEncoder(fake, tmp_path / "cache").encode_image_dense(frames[0])
    CachedEncoder(fake, tmp_path / "cache").encode_image_dense(frames[0])
    assert fake.image_calls == 1
    weights.write_bytes(b"second, longer")
    again = CachedEncoder(fake, tmp_path / "cache")
    again.encode_image_dense(frames[0])
    assert fake.image_calls == 2 and again.cache.stats.misses == 1


def test_bridge_key_names_its_weight_files(lite0):
    files = lite0.weights_files
    assert len(files) == 2 and all(Path(f).is_file() for f in files)
    assert "|weights=" in encoder_key(lite0)


def test_frame_hash():
    a = random_rgb(8, 8)
    assert frame_hash(a) == frame_hash(a.copy())
    assert frame_hash(a) != frame_hash(a.reshape(8, 8, 3)[:, ::-1].copy())
    assert frame_hash(np.zeros((8, 16, 3), np.uint8)) != frame_hash(np.zeros((16, 8, 3), np.uint8))


def test_default_cache_dir(monkeypatch, tmp_path):
    monkeypatch.setenv("INSITU_CACHE", str(tmp_path))
    assert default_cache_dir() == tmp_path
    monkeypatch.delenv("INSITU_CACHE")
    assert default_cache_dir().parts[-2:] == ("insitu", "features")


def test_dimension_mismatch_is_a_miss(tmp_path, frames):
    enc = CachedEncoder(FakeEncoder(), tmp_path)
    enc.encode_image_dense(frames[0])
    other = FeatureCache(tmp_path, "fake", dim=32)
    assert other.get(frame_hash(frames[0])) is None


class TestTextMemo:
    def test_remembers_texts_and_passes_the_rest_through(self, frames):
        fake = FakeEncoder()
        fake.zero_shot_temperature = 0.3
        memo = TextMemo(fake, max_texts=2)
        a = memo.encode_text(["a", "b", "a"])
        # numpy whatever the encoder returns (the fake: torch), so a search needs no torch
        assert isinstance(a, np.ndarray) and a.dtype == np.float32
        assert fake.text_calls == 1 and np.array_equal(a[0], a[2])
        assert np.array_equal(memo.encode_text(["b"])[0], a[1]) and fake.text_calls == 1
        memo.encode_text(["c"])  # over max_texts: "a", the least recently used, is dropped
        memo.encode_text(["b"])
        assert fake.text_calls == 2
        memo.encode_text(["a"])
        assert fake.text_calls == 3
        assert memo.encode_text([]).shape == (0, 16)
        assert memo.name == "fake" and memo.zero_shot_temperature == 0.3
        assert memo.encode_image_dense(frames[0]).dim == 16 and fake.image_calls == 1

    def test_a_new_process_reads_texts_from_disk(self, tmp_path):
        fake = FakeEncoder()
        first = TextMemo(fake, root=tmp_path).encode_text(["a cat", "a dog"])
        again = TextMemo(fake, root=tmp_path)  # what a new process builds
        assert np.array_equal(again.encode_text(["a dog", "a cat"]), first[::-1])
        assert fake.text_calls == 1
        (path,) = [p for p in again.folder.iterdir() if p.name == again._path("a cat").name]
        path.write_bytes(b"not an array")  # unreadable: embedded again, not an error
        assert np.array_equal(TextMemo(fake, root=tmp_path).encode_text(["a cat"])[0], first[0])
        assert fake.text_calls == 2
        other = FakeEncoder("fake-b")  # another encoder never reads these
        TextMemo(other, root=tmp_path).encode_text(["a cat"])
        assert other.text_calls == 1

    def test_a_text_file_saved_another_way_is_still_read_and_a_wrong_one_is_not(self, tmp_path):
        # The fast read takes the file as the memo writes it; any other valid .npy of the
        # right shape and dtype still reads (np.load), a wrong shape or dtype is embedded again.
        fake = FakeEncoder()
        memo = TextMemo(fake, root=tmp_path)
        v = memo.encode_text(["a cat", "a dog"])
        path = memo._path("a cat")
        np.save(path, np.asfortranarray(v[0].reshape(16, 1)).reshape(16))  # same values
        with path.open("r+b") as f:  # a longer header than np.save writes, same array
            data = f.read()
        magic, rest = data[:10], data[10:]
        hlen = int.from_bytes(magic[8:10], "little")
        header = rest[:hlen].rstrip(b"\n") + b" " * 64 + b"\n"
        path.write_bytes(magic[:8] + len(header).to_bytes(2, "little") + header + rest[hlen:])
        got = TextMemo(fake, root=tmp_path).encode_text(["a cat"])
        assert np.array_equal(got[0], v[0]) and fake.text_calls == 1
        np.save(memo._path("a dog"), v[1].astype(np.float64))  # wrong dtype: embedded again
        TextMemo(fake, root=tmp_path).encode_text(["a dog"])
        assert fake.text_calls == 2
