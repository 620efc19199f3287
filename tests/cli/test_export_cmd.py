"""``insitu export`` on a version processed from real RedKitchen frames: the mesh as GLB and
PLY, the objects with the user's names in their index, and the voxel point cloud."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import trimesh

from insitu.capture import CaptureOptions
from insitu.cli import main
from insitu.fusion import FusionConfig
from insitu.spaces import ProcessOptions, process_capture
from insitu.store import Store

sys.path.insert(0, str(Path(__file__).parents[1] / "models"))
from encoder_fakes import FakeEncoder


def test_export_writes_what_it_says(redkitchen, tmp_path, capsys):
    data = tmp_path / "data"
    options = ProcessOptions(
        capture=CaptureOptions(max_frames=3, stride=50), fusion=FusionConfig(voxel_size_m=0.08)
    )
    with Store(data) as store:
        v = process_capture(
            store, "kitchen", redkitchen, options, encoder=FakeEncoder(), progress=False
        )
        first = json.loads((v.path / "objects.json").read_text())[0]["key"]
        store.add_label("kitchen", v.name, "rename", {"key": first, "name": "the big one"})
    out = tmp_path / "export"
    assert (
        main(
            ["export", "kitchen", "--data", str(data), "--out", str(out), "--points", "--features"]
        )
        == 0
    )
    said = capsys.readouterr().out
    for name in ("mesh.glb", "mesh.ply", "objects/index.json", "points.ply"):
        assert (out / name).stat().st_size > 0 and str(out / name) in said, name
    assert "gravity-aligned" in said
    index = json.loads((out / "objects" / "index.json").read_text())
    named = next(e for e in index["objects"] if e["key"] == first)
    assert named["name"] == "the big one" and named["box"]["axes"][2] == index["up"]
    points = trimesh.load(out / "points.ply")
    assert {"object_id", "f0", "f15"} <= set(
        points.metadata["_ply_raw"]["vertex"]["data"].dtype.names
    )


def test_objects_lists_labelled_sizes_and_says_what_it_exported(redkitchen, tmp_path, capsys):
    data = tmp_path / "data"
    options = ProcessOptions(
        capture=CaptureOptions(max_frames=2, stride=50),
        fusion=FusionConfig(voxel_size_m=0.08),
        object_views=False,
    )
    with Store(data) as store:
        process_capture(
            store, "kitchen", redkitchen, options, encoder=FakeEncoder(), progress=False
        )
    out = tmp_path / "objs"
    assert main(["objects", "kitchen", "--data", str(data), "--export", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    header = next(line for line in lines if "size (cm)" in line)
    assert header.split()[:4] == ["object", "class", "voxels", "size"] and "score" in header
    assert any("score: how sure its class is" in line for line in lines)
    n = int(lines[0].split(": ")[1].split()[0])
    rows = lines[lines.index(header) + 1 :][:n]
    assert n and len(rows) == n
    for row in rows:
        size = row[header.index("size") :].split()[:5]
        dims = [float(size[0]), float(size[2]), float(size[4])]
        assert size[1] == size[3] == "x" and min(dims) >= 8  # at least one 8 cm voxel, in cm
    index = json.loads((out / "index.json").read_text())
    meshed = sum(e["file"] is not None for e in index["objects"])
    assert f"wrote {meshed} object meshes" in lines[-1] and str(out) in lines[-1]
    assert len(list(out.glob("*.glb"))) == meshed
