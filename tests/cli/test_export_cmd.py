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
