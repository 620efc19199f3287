"""The command line, end to end on small inputs."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from insitu.cli import main


def test_info_prints_the_detected_format(redkitchen, capsys):
    assert main(["info", str(redkitchen), "--max-frames", "2", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["format"] == "7scenes"
    assert info["selected_frames"] == 2
    assert info["depth_resolution"] == "640x480"


def test_fuse_writes_volume_and_meshes(redkitchen, tmp_path, capsys):
    out = tmp_path / "scene"
    rc = main(
        [
            "fuse",
            str(redkitchen),
            "--max-frames",
            "3",
            "--stride",
            "10",
            "--voxel",
            "0.05",
            "--out",
            str(out),
            "--no-progress",
        ]
    )
    assert rc == 0
    for name in ("volume.json", "volume.npz", "mesh.ply", "mesh.glb"):
        assert (out / name).stat().st_size > 0
    summary = capsys.readouterr().out
    assert "fused 3 frames (0 skipped)" in summary and "vertices" in summary


def test_bad_capture_gives_a_clear_error(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("hello")
    assert main(["fuse", str(tmp_path), "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert "not a known capture format" in err and "7scenes" in err


@pytest.mark.parametrize("flag", ["--stride=0", "--max-frames=0", "--max-depth=-1"])
def test_bad_options_are_rejected(redkitchen, flag, capsys):
    assert main(["info", str(redkitchen), flag]) == 1
    assert "must be" in capsys.readouterr().err


def test_no_command_prints_help(capsys):
    assert main([]) == 2
    assert "fuse" in capsys.readouterr().out


def test_process_objects_and_views_options(redkitchen, tmp_path, capsys):
    """The default keeps object-centred features; --objects flood and --no-object-views
    give the paper's objects without them."""
    from insitu.scene.io import load_scene
    from insitu.store import Store

    base = ["process", str(redkitchen), "--max-frames", "3", "--stride", "10", "--voxel", "0.08"]
    base += [
        "--data",
        str(tmp_path / "data"),
        "--space",
        "k",
        "--create",
        "--encoder",
        "bridge:lite0",
    ]
    base += ["--cache", str(tmp_path / "cache")]
    capsys.readouterr()
    assert main(base) == 0
    # Every stage says so as it starts (loading the model takes seconds before any bar).
    err = capsys.readouterr().err
    starts = [
        "loading encoder bridge:lite0 ...",
        "encoding and fusing frames",
        "encode+fuse",  # its bar
        "meshing and finding objects ...",
        "encoding each object's best views ...",
        "saving the version into space 'k' ...",
        "  save: ",
    ]
    at = [err.find(s) for s in starts]
    assert -1 not in at and at == sorted(at), err
    assert main([*base, "--objects", "flood", "--no-object-views", "--no-progress"]) == 0
    assert capsys.readouterr().err == ""
    store = Store(tmp_path / "data")
    default, flood = (load_scene(store.get_version("k", v).path) for v in ("v000", "v001"))
    assert default.object_features is not None
    assert default.object_features.shape == (len(default.objects) + 1, 384)
    assert flood.object_features is None
    assert default.up is not None and abs(np.linalg.norm(default.up) - 1) < 1e-6


def test_process_uses_the_user_feature_cache_by_default(redkitchen, tmp_path, monkeypatch, capsys):
    """With no --cache, maps go to the platform's user cache (XDG on Linux), and a second
    process of the same capture reads every map back."""
    from insitu.store import Store

    monkeypatch.delenv("INSITU_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    base = ["process", str(redkitchen), "--max-frames", "2", "--stride", "20", "--voxel", "0.08"]
    base += [
        "--data",
        str(data := tmp_path / "data"),
        "--space",
        "k",
        "--create",
        "--encoder",
        "bridge:lite0",
    ]
    base += ["--no-object-views", "--no-progress"]
    for _ in range(2):
        assert main(base) == 0
    folder = tmp_path / "xdg" / "insitu" / "features"
    assert len(list(folder.glob("*/*/*.npz"))) == 2
    caches = [v.manifest["timings"]["feature_cache"] for v in Store(data).list_versions("k")]
    assert [(c["hits"], c["misses"]) for c in caches] == [(0, 2), (2, 0)]
    assert caches[0]["folder"].startswith(str(folder))
    assert f"2 of 2 feature maps from {folder}" in capsys.readouterr().out


def test_query_writes_a_heat_map_only_when_asked(redkitchen, tmp_path, monkeypatch, capsys):
    from insitu.store import Store

    monkeypatch.delenv("INSITU_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    data = tmp_path / "data"
    args = ["process", str(redkitchen), "--max-frames", "2", "--stride", "20", "--voxel", "0.08"]
    args += ["--data", str(data), "--space", "k", "--create", "--encoder", "bridge:lite0"]
    assert main([*args, "--no-object-views", "--no-progress", "--no-cache"]) == 0
    # --no-cache: no feature map or text written (the bridge keeps its 1000 class-name
    # embeddings in the user cache folder all the same, when this process embedded them)
    written = {p.parent.name for p in (tmp_path / "xdg").glob("**/*.np*")}
    assert written <= {"bridge-classes"}, written
    assert "feature_cache" not in Store(data).get_version("k", "latest").manifest["timings"]
    monkeypatch.chdir(tmp_path)
    capsys.readouterr()
    assert main(["query", "--data", str(data), "k", "a chair", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["objects"] and "mesh" not in res
    assert not list(tmp_path.glob("*.glb"))
    out = tmp_path / "heat.glb"
    assert main(["query", "--data", str(data), "k", "a chair", "--out", str(out)]) == 0
    assert out.stat().st_size > 0 and f"heat map -> {out}" in capsys.readouterr().out

    # A cold process searches without torch (numpy MiniLM, numpy products over the fp16
    # cells) and ranks as this process does with torch's kernels.
    probe = (
        "import atexit, json, sys\n"
        "atexit.register(lambda: print(json.dumps('torch' in sys.modules), file=sys.__stderr__))\n"
        "from insitu.cli import main\n"
        f"sys.exit(main({['query', '--data', str(data), 'k', 'a chair', '--json', '--no-server']!r}))\n"
    )
    cold = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True)
    assert cold.returncode == 0, cold.stderr
    assert json.loads(cold.stderr.strip().splitlines()[-1]) is False, "the search imported torch"
    got = json.loads(cold.stdout)["objects"]
    assert [o["key"] for o in got] == [o["key"] for o in res["objects"]]
    assert [o["score"] for o in got] == pytest.approx(
        [o["score"] for o in res["objects"]], abs=2e-3
    )


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--voxel", "0"], "--voxel must be in [0.001, 1] m, got 0.0"),
        (["--trunc", "0.5"], "--trunc must be in [1, 20], got 0.5"),
        (["--max-depth", "-1"], "--max-depth must be > 0, got -1.0"),
        (["--stride", "0"], "--stride must be >= 1, got 0"),
        (["--max-frames", "0"], "--max-frames must be >= 1, got 0"),
        (["--color-scale", "5"], "--color-scale must be in (0, 4], got 5.0"),
        (["--color-intrinsics", "0,525,314,238"], "--color-intrinsics: fx, fy, cx and cy"),
    ],
)
def test_option_errors_name_the_flag(redkitchen, tmp_path, capsys, flags, message):
    assert main(["fuse", str(redkitchen), *flags, "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert message in err
    assert "_m " not in err and "voxels " not in err and "color_" not in err
    assert not (tmp_path / "o").exists()


def test_an_empty_folder_is_called_empty(tmp_path, capsys):
    (tmp_path / "scan").mkdir()
    assert main(["info", str(tmp_path / "scan")]) == 1
    err = capsys.readouterr().err
    assert "the folder is empty" in err and "colour and depth images" in err
    assert "frame-NNNNNN" in err and "rgb.txt, depth.txt" in err  # what each layout needs
