"""Processing captures into stored versions, searching them, atomicity of versions."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from insitu.errors import NotFound
from insitu.fusion import FusionConfig
from insitu.scene.build import build_scene
from insitu.spaces import ProcessOptions, open_scene, open_volume, process_capture, search
from insitu.store import Store
from insitu.synth import CLASS_NAMES, make_room, write_capture
from insitu.synth.oracle import OracleEncoder


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    root = tmp_path_factory.mktemp("spaces")
    cap = write_capture(
        make_room(4, n_objects=6), root / "cap", n_frames=16, width=160, height=120, seed=4
    )
    vocab = root / "classes.txt"
    vocab.write_text(
        "\n".join(
            n + (" [stuff]" if n in ("floor", "wall", "ceiling") else "") for n in CLASS_NAMES
        )
    )
    opts = ProcessOptions(fusion=FusionConfig(voxel_size_m=0.05), vocabulary_file=str(vocab))
    return cap, OracleEncoder(cap, dim=16), opts


def test_process_creates_versions_in_order(synthetic, tmp_path):
    cap, enc, opts = synthetic
    store = Store(tmp_path / "data")
    v0 = process_capture(store, "home", cap, opts, encoder=enc, progress=False)
    v1 = process_capture(store, "home", cap, opts, encoder=enc, progress=False)
    assert (v0.name, v1.name) == ("v000", "v001")
    assert v0.manifest["encoder"] == enc.name
    assert v0.manifest["capture"]["frames_used"] == 16
    _, scene = open_scene(store, "home", "v000")
    assert isinstance(scene.cell_features, np.memmap)  # memory-mapped, not read whole
    listed = store.list_objects("home", "v000")
    assert sorted(o["key"] for o in listed) == sorted(o.key for o in scene.objects)


def test_search_a_stored_version(synthetic, tmp_path):
    cap, enc, opts = synthetic
    store = Store(tmp_path / "data")
    process_capture(store, "home", cap, opts, encoder=enc, progress=False)
    _, scene, res = search(store, "home", "chair", encoder=enc)
    assert len(res.relevance) == scene.mesh.n_vertices
    if any(o.class_name == "chair" for o in scene.objects):
        assert res.objects[0].class_name == "chair"


def test_a_version_keeps_its_objects_feature_sums_and_a_merge_drops_them(synthetic, tmp_path):
    # The sums a first search needs are stored with the version (no pass over every cell),
    # equal to those made from the cells; a merged copy has other objects and makes its own.
    from insitu.learn.actions import merge_objects
    from insitu.scene.scene import object_feature_sums

    cap, enc, opts = synthetic
    store = Store(tmp_path / "data")
    process_capture(store, "home", cap, opts, encoder=enc, progress=False)
    _, scene = open_scene(store, "home", "v000")
    assert scene.object_sums is not None
    fresh = replace(scene, object_sums=None)
    np.testing.assert_allclose(object_feature_sums(scene), object_feature_sums(fresh), atol=1e-4)
    things = [o.key for o in scene.objects if not o.stuff][:2]
    merged = merge_objects(scene, things)
    assert merged.object_sums is None
    sums = object_feature_sums(merged)
    assert sums.shape == (len(merged.objects) + 1, scene.feature_dim)
    kept = merged.object(things[0]).object_id
    np.testing.assert_allclose(
        sums[kept],
        sum(object_feature_sums(fresh)[scene.object(k).object_id] for k in things),
        rtol=1e-4,
        atol=1e-3,
    )


def test_a_failed_first_version_leaves_no_empty_space(synthetic, tmp_path, monkeypatch):
    cap, enc, opts = synthetic
    store = Store(tmp_path / "data")

    def boom(*a, **k):
        raise RuntimeError("the image model failed")

    monkeypatch.setattr("insitu.spaces.process.describe_objects", boom)
    with pytest.raises(RuntimeError, match="image model"):
        process_capture(store, "home", cap, opts, encoder=enc, progress=False)
    assert [s.name for s in store.list_spaces()] == []
    monkeypatch.undo()
    process_capture(store, "home", cap, opts, encoder=enc, progress=False)  # and it can be made
    monkeypatch.setattr("insitu.spaces.process.describe_objects", boom)
    with pytest.raises(RuntimeError):
        process_capture(store, "home", cap, opts, encoder=enc, progress=False)
    assert [v.name for v in store.list_versions("home")] == ["v000"]  # an existing space stays


def test_a_crash_while_writing_leaves_no_version(synthetic, tmp_path, monkeypatch):
    cap, enc, opts = synthetic
    store = Store(tmp_path / "data")
    process_capture(store, "home", cap, opts, encoder=enc, progress=False)

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr("insitu.spaces.process.save_scene", boom)
    with pytest.raises(OSError, match="disk full"):
        process_capture(store, "home", cap, opts, encoder=enc, progress=False)
    assert [v.name for v in store.list_versions("home")] == ["v000"]
    assert sorted(
        p.name for p in (tmp_path / "data" / "home").iterdir() if p.name.startswith("v")
    ) == ["v000"]
    open_scene(store, "home", "v000")  # the earlier version is intact


def test_encoder_mismatch_is_refused(synthetic, tmp_path):
    cap, enc, opts = synthetic
    store = Store(tmp_path / "data")
    process_capture(store, "home", cap, opts, encoder=enc, progress=False)
    other = OracleEncoder(cap, dim=16)
    other.name = "another-space"
    with pytest.raises(Exception, match="encoder"):
        search(store, "home", "chair", encoder=other)


TINY_OPENCLIP = {  # an open_clip architecture small enough for tests
    "embed_dim": 32,
    "vision_cfg": {"image_size": 32, "layers": 2, "width": 64, "patch_size": 8, "head_width": 32},
    "text_cfg": {"context_length": 77, "vocab_size": 49408, "width": 64, "heads": 2, "layers": 2},
}


def _tiny_checkpoint(path, seed: int):
    import open_clip
    import torch

    from insitu.models.openclip import register_openclip_config

    register_openclip_config("insitu-tiny", TINY_OPENCLIP)
    torch.manual_seed(seed)
    torch.save(open_clip.create_model("insitu-tiny").state_dict(), path)


def test_a_checkpoint_encoder_is_reloaded_from_its_full_spec(synthetic, tmp_path, monkeypatch):
    """A version made with ``openclip:MODEL@ckpt.pt`` (a relative path) keeps the whole
    path and the weights' SHA-256: search reloads it from anywhere, and refuses a checkpoint
    file that has changed since."""
    from insitu.errors import ConfigError
    from insitu.models.registry import weights_sha256

    cap, _, opts = synthetic
    models = tmp_path / "models"
    models.mkdir()
    _tiny_checkpoint(models / "tiny.pt", seed=0)
    monkeypatch.chdir(models)
    opts = ProcessOptions(
        encoder="openclip:insitu-tiny@tiny.pt",
        capture=opts.capture.__class__(max_frames=3),
        fusion=opts.fusion,
        vocabulary_file=opts.vocabulary_file,
        object_views=False,
    )
    store = Store(tmp_path / "data")
    v = process_capture(store, "home", cap, opts, progress=False)
    assert v.manifest["encoder"] == "openclip:insitu-tiny@tiny.pt"  # the embedding space
    assert v.manifest["encoder_spec"] == f"openclip:insitu-tiny@{models / 'tiny.pt'}"
    assert v.manifest["encoder_weights_sha256"] == weights_sha256(v.manifest["encoder_spec"])
    monkeypatch.chdir(tmp_path)  # elsewhere: the file name alone would not be found
    _, scene, res = search(store, "home", "a chair")
    assert len(res.relevance) == scene.mesh.n_vertices
    _tiny_checkpoint(models / "tiny.pt", seed=1)  # other weights under the same name
    with pytest.raises(ConfigError, match="SHA-256"):
        search(store, "home", "a chair")


def test_a_capture_that_yields_no_surface_stores_no_version(synthetic, tmp_path):
    from dataclasses import replace

    from insitu.errors import CaptureError

    cap, enc, opts = synthetic
    store = Store(tmp_path / "data")
    store.create_space("home")
    nothing = replace(opts, fusion=FusionConfig(voxel_size_m=0.05, depth_max_m=0.01))
    with pytest.raises(CaptureError, match="no surface was reconstructed"):
        process_capture(store, "home", cap, nothing, encoder=enc, progress=False)
    assert store.list_versions("home") == []


def test_versions_keep_no_volume_by_default(synthetic, tmp_path):
    """The scene alone serves search and objects; asking for the volume says how to keep it."""
    cap, enc, opts = synthetic
    store = Store(tmp_path / "data")
    v = process_capture(store, "home", cap, opts, encoder=enc, progress=False)
    assert not any(name.startswith("volume/") for name in v.manifest["files"])
    assert v.manifest["volume_kept"] is False
    _, scene, res = search(store, "home", "chair", encoder=enc)
    assert len(res.relevance) == scene.mesh.n_vertices and scene.objects
    with pytest.raises(NotFound, match=r"home/v000 has no fused volume.*--keep-volume"):
        open_volume(store, "home")


def test_a_kept_volume_re_extracts_the_version(synthetic, tmp_path):
    cap, enc, opts = synthetic
    store = Store(tmp_path / "data")
    v = process_capture(
        store, "home", cap, replace(opts, keep_volume=True), encoder=enc, progress=False
    )
    assert v.manifest["volume_kept"] is True
    _, volume = open_volume(store, "home", v.name)
    _, stored = open_scene(store, "home", v.name)
    again = build_scene(volume, stored.vocabulary, encoder_name=enc.name)
    np.testing.assert_array_equal(again.mesh.vertices, stored.mesh.vertices)  # exact geometry
    np.testing.assert_array_equal(again.voxel_coords, stored.voxel_coords)
    # Features from the fp16 means: the stored (fp16) scene features to fp16 precision.
    np.testing.assert_allclose(
        again.voxel_features.astype(np.float32), stored.voxel_features, atol=2e-3
    )


def test_repeated_searches_reuse_the_open_version(synthetic, tmp_path, monkeypatch):
    """The Python API keeps a searched version open (scene, features, negatives), as the
    server does; a re-created space is opened afresh."""
    import insitu.spaces.named_search

    cap, enc, opts = synthetic
    store = Store(tmp_path / "data")
    process_capture(store, "home", cap, opts, encoder=enc, progress=False)
    opened = []
    real = insitu.spaces.named_search.load_scene
    monkeypatch.setattr(
        insitu.spaces.named_search, "load_scene", lambda p: opened.append(p) or real(p)
    )
    _, _, first = search(store, "home", "chair", encoder=enc)
    _, _, again = search(store, "home", "a table", encoder=enc)
    assert len(opened) == 1 and first.text == "chair" and again.text == "a table"
    store.delete_space("home")
    process_capture(store, "home", cap, opts, encoder=enc, progress=False)
    search(store, "home", "chair", encoder=enc)
    assert len(opened) == 2


def test_a_search_sees_names_given_since_the_last_one(synthetic, tmp_path):
    """Searches reuse the version's objects as the user sees them only while nothing in the
    store changed: a rename made through another store of the same data (another process)
    or undone is in the next search's objects."""
    import threading

    from insitu.spaces.labels import act

    cap, enc, opts = synthetic
    store = Store(tmp_path / "data")
    process_capture(store, "home", cap, opts, encoder=enc, progress=False)
    _, _, first = search(store, "home", "chair", encoder=enc, config=None)
    key = first.objects[0].key
    before = store.revision()
    assert store.revision() == before  # reading changes nothing

    other = Store(tmp_path / "data")
    label = act(other, "home", "v000", "rename", {"key": key, "name": "Joe's chair"})
    assert store.revision() != before
    _, _, named = search(store, "home", "chair", encoder=enc)
    assert {o.key: o.name for o in named.objects}[key] == "Joe's chair"

    # An undo from another thread of this process (its own connection).
    worker = threading.Thread(target=store.undo_label, args=("home", label.id))
    worker.start()
    worker.join()
    _, _, undone = search(store, "home", "chair", encoder=enc)
    assert {o.key: o.name for o in undone.objects}[key] is None
    other.close()
