"""Regression tests of the attack run's findings, each with the input that failed: huge
version numbers, over-long archive names, image bombs, impossible cameras, chunked bodies,
the zip-bomb message, colour intrinsics on upload, concurrent searches with new texts."""

from __future__ import annotations

import io
import shutil
import tarfile
import threading
import tracemalloc
import zipfile

import numpy as np
import pytest
from PIL import Image
from server_helpers import (
    API,
    MiniLMOracle,
    TinyEncoder,
    client_for,
    snapshot,
    wait_job,
    zip_folder,
)
from test_fuzz import png_header_only, png_of, small_capture

from insitu.capture.imageio import image_limits, read_depth_u16
from insitu.errors import CaptureError

MiB = 1 << 20
UPLOAD = f"{API}/spaces/home/versions"
ZIP = {"Content-Type": "application/zip"}


def test_version_numbers_past_sqlite_are_422(shared_client):
    for path in (
        "/spaces/home/versions/99999999999999999999",
        "/spaces/home/diff?base=v000&version=99999999999999999999",
        "/spaces/home/diff?base=99999999999999999999",
        "/spaces/home/versions/99999999999999999999/mesh",
    ):
        r = shared_client.get(API + path)
        assert r.status_code == 422, (path, r.text)
        assert "version numbers go up to" in r.json()["detail"]
    assert shared_client.get(f"{API}/spaces/home/versions/9223372036854775807").status_code == 404


def _zip(entries: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in entries.items():
            zf.writestr(name, data)
    return buf.getvalue()


def _tar(entries: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.GNU_FORMAT) as tf:
        for name, data in entries.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tf.addfile(info, io.BytesIO(data))
    return buf.getvalue()


@pytest.mark.parametrize("pack", [_zip, _tar], ids=["zip", "tar"])
def test_archive_names_the_file_system_refuses_are_422(client, data_dir, pack):
    before = snapshot(data_dir)
    nested = "/".join(["d" * 40] * 120) + "/frame.png"  # a 4900-byte path
    for name, why in (("n" * 256, "longer than 255 bytes"), (nested, "longer than 1024 bytes")):
        r = client.post(UPLOAD, content=pack({name: b"x"}), headers=ZIP)
        assert r.status_code == 422, r.text
        assert why in r.json()["detail"] and len(r.json()["detail"]) < 300
    assert snapshot(data_dir) == before


def test_a_png_claiming_30000_pixels_square_is_422(client, synth, tmp_path):
    bomb = png_header_only(30000, 30000)
    body = small_capture(
        tmp_path, synth, "bomb", lambda f: (f / "frame-000001.depth.png").write_bytes(bomb)
    )
    r = client.post(UPLOAD, content=body, headers=ZIP)
    assert r.status_code == 422, r.text
    assert "frame-000001.depth.png" in r.json()["detail"]


def test_a_12000_pixel_depth_png_is_refused_from_its_header(client, synth, tmp_path):
    """The attack: a 99 KB zip whose 16-bit depth PNG is 12000 x 12000 (under Pillow's own
    limit) cost 8 s and 2.1 GB before it was refused. Now its header is enough."""
    big = png_of(12000, 12000)
    body = small_capture(
        tmp_path, synth, "big", lambda f: (f / "frame-000001.depth.png").write_bytes(big)
    )
    assert len(body) < 200_000
    tracemalloc.start()
    try:
        r = client.post(UPLOAD, content=body, headers=ZIP)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert r.status_code == 422, r.text
    assert "12000 x 12000 pixels, over the limit" in r.json()["detail"]
    assert peak < 100 * MiB, f"{peak / MiB:.0f} MiB"  # one decoded image alone is 288 MB


def test_image_limits_are_checked_before_decoding(tmp_path):
    path = tmp_path / "d.png"
    path.write_bytes(png_header_only(5000, 5000))  # its pixel data is not a valid image
    with pytest.raises(CaptureError, match="over the limit of 1,000,000 pixels per image"):
        with image_limits(max_image_pixels=1_000_000):
            read_depth_u16(path)
    small = tmp_path / "s.png"
    Image.fromarray(np.zeros((100, 100), np.uint16)).save(small)
    with image_limits(max_total_pixels=25_000) as budget:
        read_depth_u16(small)
        read_depth_u16(small)
        with pytest.raises(CaptureError, match="more than 25,000 pixels in all"):
            read_depth_u16(small)
    assert budget.used == 30_000
    assert read_depth_u16(small).shape == (100, 100)  # outside: no limit


def test_a_capture_over_the_pixel_or_frame_limits_is_422(synth, data_dir, tmp_path):
    body = small_capture(tmp_path, synth, "three", None)
    with client_for(synth, data_dir, max_capture_pixels=100_000) as c:
        r = c.post(UPLOAD, content=body, headers=ZIP)
        assert r.status_code == 422 and "pixels in all" in r.json()["detail"], r.text
    with client_for(synth, data_dir, max_capture_frames=2) as c:
        r = c.post(UPLOAD, content=body, headers=ZIP)
        assert r.status_code == 422 and "over the limit of 2" in r.json()["detail"], r.text


def _depth_half_size(folder) -> None:
    p = folder / "frame-000001.depth.png"
    d = np.asarray(Image.open(p))
    Image.fromarray(np.ascontiguousarray(d[::2, ::2])).save(p)


@pytest.mark.parametrize(
    ("name", "change", "why"),
    [
        (
            "zero",
            lambda f: (f / "camera-intrinsics.txt").write_text("0 0 0\n0 0 0\n0 0 0\n"),
            "focal length",
        ),
        (
            "nan",
            lambda f: (f / "camera-intrinsics.txt").write_text("nan 0 nan\n0 nan nan\n0 0 1\n"),
            "NaN",
        ),
        (
            "negative",
            lambda f: (f / "camera-intrinsics.txt").write_text(
                "-138.6 0 79.5\n0 -138.6 59.5\n0 0 1\n"
            ),
            "focal length",
        ),
        ("half-size-depth", _depth_half_size, "principal point"),
    ],
)
def test_impossible_cameras_are_refused_at_upload(
    client, synth, data_dir, tmp_path, name, change, why
):
    """Formerly: all-zero K accepted (202) then "internal error: ZeroDivisionError"; NaN K
    stored an empty version; a negative focal length one without objects; a half-size depth
    image fused with the full-size K."""
    before = snapshot(data_dir)
    r = client.post(UPLOAD, content=small_capture(tmp_path, synth, name, change), headers=ZIP)
    assert r.status_code == 422, r.text
    assert why in r.json()["detail"] and "frame" in r.json()["detail"]
    assert snapshot(data_dir) == before


def test_a_chunked_json_body_over_the_limit_is_413(shared_client):
    def chunks():
        yield b'{"name": "big", "description": "'
        for _ in range(20):
            yield b"y" * (64 * 1024)
        yield b'"}'

    r = shared_client.post(
        f"{API}/spaces", content=chunks(), headers={"Content-Type": "application/json"}
    )
    assert r.status_code == 413, r.text
    assert "limited to" in r.json()["detail"]
    small = shared_client.post(
        f"{API}/spaces",
        content=iter([b'{"name": "chunked",', b' "description": "ok"}']),
        headers={"Content-Type": "application/json"},
    )
    assert small.status_code == 201, small.text  # a small chunked body still works
    assert shared_client.delete(f"{API}/spaces/chunked").status_code == 204


def test_the_zip_bomb_message_names_the_member_that_expands(client):
    body = _zip({"readme.txt": b"a capture", "zeros.bin": b"\0" * (20 * MiB)})
    r = client.post(UPLOAD, content=body, headers=ZIP)
    assert r.status_code == 422
    assert "'zeros.bin'" in r.json()["detail"] and "readme" not in r.json()["detail"]


def test_colour_intrinsics_and_capture_options_on_upload(synth, data_dir):
    # The tiny encoder takes any image (the oracle knows only unscaled frames).
    with client_for(synth, data_dir, with_encoder=TinyEncoder()) as client:
        K = "138.5640646055102,138.5640646055102,79.5,59.5"  # the synthetic colour camera's own
        q = f"color_intrinsics={K}&intrinsics={K}&min_confidence=0&color_scale=0.5&max_frames=3"
        r = client.post(f"{UPLOAD}?{q}", content=zip_folder(synth.day1), headers=ZIP)
        assert r.status_code == 202, r.text
        job = wait_job(client, r.json()["id"])
        assert job["state"] == "done", job["error"]
        manifest = client.get(f"{UPLOAD}/{job['result']['version']}").json()["manifest"]
        options = manifest["capture"]["options"]
        assert options["color_intrinsics"] == [138.5640646055102, 138.5640646055102, 79.5, 59.5]
        assert (options["color_scale"], options["min_confidence"], options["max_frames"]) == (
            0.5,
            0,
            3,
        )
        # The option reaches the reader: intrinsics of another camera are refused by the check.
        bad = client.post(
            f"{UPLOAD}?color_intrinsics=525,525,320,240",
            content=zip_folder(synth.day1),
            headers=ZIP,
        )
        assert bad.status_code == 422 and "colour principal point" in bad.json()["detail"], bad.text


def test_redkitchen_uploads_with_its_colour_camera(redkitchen, synth, data_dir, tmp_path):
    """7-Scenes' colour is not registered to its depth: without the colour camera's K the
    colour would be projected with the depth camera's."""
    folder = tmp_path / "redkitchen"
    folder.mkdir()
    shutil.copy(redkitchen / "camera-intrinsics.txt", folder)
    for i in range(3):
        for part in ("color.jpg", "depth.png", "pose.txt"):
            shutil.copy(redkitchen / f"frame-{i:06d}.{part}", folder)
    with client_for(synth, data_dir, with_encoder=TinyEncoder(), voxel_size_m=0.05) as c:
        r = c.post(
            f"{UPLOAD}?color_intrinsics=525,525,320,240", content=zip_folder(folder), headers=ZIP
        )
        assert r.status_code == 202, r.text
        job = wait_job(c, r.json()["id"], timeout_s=120)
        assert job["state"] == "done", job
        manifest = c.get(f"{UPLOAD}/{job['result']['version']}").json()["manifest"]
    assert manifest["capture"]["options"]["color_intrinsics"] == [525, 525, 320, 240]
    assert manifest["counts"]["faces"] > 0


def test_concurrent_searches_with_new_texts(synth, data_dir):
    """Formerly 4 threads x 150 new texts gave ValueErrors from the shared tokenizer."""
    encoder = MiniLMOracle(synth.encoder)
    errors: list[str] = []
    with client_for(synth, data_dir, with_encoder=encoder) as c:
        assert c.get(f"{API}/spaces/home/versions/v000/search?text=warm").status_code == 200
        start = threading.Barrier(4)

        def work(w: int) -> None:
            start.wait()
            for i in range(12):
                text = f"thing {w}-{i} " + "near the window " * ((w + i) % 5)
                r = c.get(f"{API}/spaces/home/versions/v000/search", params={"text": text})
                if r.status_code != 200:
                    errors.append(f"{r.status_code} {r.text[:200]}")

        threads = [threading.Thread(target=work, args=(w,)) for w in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    assert not errors, errors


def test_a_version_with_an_empty_mesh_is_409_everywhere(synth, data_dir):
    """Versions stored before empty captures were refused: every route that needs the
    surface says so the same way (it was 200 with 0 vertices for rgb, 422 for object)."""
    folder = data_dir / "home" / "v001"
    np.save(folder / "mesh_faces.npy", np.zeros((0, 3), np.int64))
    with client_for(synth, data_dir) as c:
        base = f"{API}/spaces/home/versions/v001"
        for path in (
            "/mesh",
            "/mesh?color=object",
            "/mesh?format=ply&color=class",
            "/search?text=tv",
            "/search/relevance?text=tv",
            "/objects/tv:0/mesh",
        ):
            r = c.get(base + path)
            assert r.status_code == 409, (path, r.text)
            assert "empty mesh" in r.json()["detail"], (path, r.text)
        assert c.get(f"{API}/spaces/home/versions/v000/mesh").status_code == 200
