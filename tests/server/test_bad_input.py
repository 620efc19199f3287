"""Bad input: every case gets the right 4xx with a JSON message saying what was wrong, and
the store (spaces, versions, objects, labels, jobs, files, uploads) is unchanged afterwards."""

from __future__ import annotations

import io
import shutil
import tarfile
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from server_helpers import API, AUTH, client_for, copy_data, snapshot, zip_folder

MiB = 1 << 20
LIMITS = {"max_upload_bytes": 4 * MiB, "max_extract_bytes": 8 * MiB, "max_members": 200}
UPLOAD = f"{API}/spaces/home/versions"
OBJECTS = f"{API}/spaces/home/versions/v000/objects"


@pytest.fixture(scope="module")
def env(synth, seeded, tmp_path_factory):
    root = tmp_path_factory.mktemp("bad")
    data = copy_data(seeded, root / "data")
    with client_for(synth, data, **LIMITS) as client:
        yield client, data, synth, root


def zip_of(entries: dict[str, bytes], *, symlinks: dict[str, str] | None = None) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in entries.items():
            info = zipfile.ZipInfo(name)
            info.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(info, data)
        for name, target in (symlinks or {}).items():
            info = zipfile.ZipInfo(name)
            info.external_attr = 0o120777 << 16
            zf.writestr(info, target)
    return buf.getvalue()


def tar_of(members: list[tuple[tarfile.TarInfo, bytes | None]], mode: str = "w") -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode=mode) as tf:
        for info, data in members:
            if data is not None:
                info.size = len(data)
            tf.addfile(info, io.BytesIO(data) if data is not None else None)
    return buf.getvalue()


def tinfo(name: str, kind: bytes = tarfile.REGTYPE, link: str = "") -> tarfile.TarInfo:
    info = tarfile.TarInfo(name)
    info.type, info.linkname = kind, link
    return info


def broken_capture(root: Path, synth, name: str, change: Callable[[Path], None]) -> bytes:
    """A zip of a copy of day 1 with ``change`` applied to the copy."""
    folder = root / name
    if not folder.exists():
        shutil.copytree(synth.day1, folder)
        change(folder)
    return zip_folder(folder)


def _truncate_color(f: Path) -> None:
    p = f / "frame-000003.color.png"
    p.write_bytes(p.read_bytes()[:300])


def _nan_pose(f: Path) -> None:
    (f / "frame-000002.pose.txt").write_text("nan 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")


def _skew_pose(f: Path) -> None:
    (f / "frame-000002.pose.txt").write_text("2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")


def _no_depth(f: Path) -> None:
    for p in f.glob("*.depth.png"):
        Image.fromarray(np.zeros((120, 160), np.uint16)).save(p)


def _rgb_depth(f: Path) -> None:
    Image.fromarray(np.zeros((120, 160, 3), np.uint8)).save(f / "frame-000001.depth.png")


def _empty_capture(f: Path) -> None:
    for p in f.glob("frame-*"):
        p.unlink()


@dataclass
class Case:
    status: int
    fragment: str
    request: Callable  # (client, synth, root) -> httpx.Response


def post_zip(body_fn: Callable, ctype: str = "application/zip", path: str = UPLOAD) -> Callable:
    return lambda c, s, r: c.post(path, content=body_fn(s, r), headers={"Content-Type": ctype})


def _half(data: bytes) -> bytes:
    return data[: len(data) // 2]


def chunks(n_bytes: int):
    block = b"\0" * MiB
    for _ in range(n_bytes // MiB):
        yield block


_rng = np.random.default_rng(0)
_LOW_ENTROPY = _rng.integers(0, 4, 9 * MiB, dtype=np.uint8).tobytes()  # ~4:1, 9 MiB

CASES: dict[str, Case] = {
    # --- archives ---
    "corrupt zip": Case(422, "zip", post_zip(lambda s, r: b"PK\x03\x04" + b"\x13" * 4000)),
    "truncated zip": Case(422, "zip", post_zip(lambda s, r: zip_folder(s.day1)[:50_000])),
    "zip with ../": Case(422, "outside", post_zip(lambda s, r: zip_of({"../evil.txt": b"x"}))),
    "zip nested ../": Case(422, "outside", post_zip(lambda s, r: zip_of({"a/../../x": b"x"}))),
    "zip absolute path": Case(422, "absolute", post_zip(lambda s, r: zip_of({"/etc/x": b"x"}))),
    "zip drive letter": Case(422, "absolute", post_zip(lambda s, r: zip_of({"C:\\x": b"x"}))),
    "zip symlink": Case(
        422, "symbolic link", post_zip(lambda s, r: zip_of({}, symlinks={"l": "/etc/passwd"}))
    ),
    "zip bomb (ratio)": Case(
        422, "zip bomb", post_zip(lambda s, r: zip_of({"zeros.bin": b"\0" * (20 * MiB)}))
    ),
    "zip over the size limit": Case(
        422, "limit", post_zip(lambda s, r: zip_of({"big.bin": _LOW_ENTROPY}))
    ),
    "too many entries": Case(
        422, "entries", post_zip(lambda s, r: zip_of({f"f{i}.txt": b"" for i in range(300)}))
    ),
    "tar with ../": Case(
        422, "outside", post_zip(lambda s, r: tar_of([(tinfo("../x"), b"x")]), "application/x-tar")
    ),
    "tar symlink": Case(
        422,
        "link",
        post_zip(
            lambda s, r: tar_of([(tinfo("l", tarfile.SYMTYPE, "/etc"), None)]), "application/x-tar"
        ),
    ),
    "tar hard link": Case(
        422,
        "link",
        post_zip(
            lambda s, r: tar_of([(tinfo("h", tarfile.LNKTYPE, "/etc/passwd"), None)]),
            "application/x-tar",
        ),
    ),
    "tar device": Case(
        422,
        "not a regular file",
        post_zip(lambda s, r: tar_of([(tinfo("dev", tarfile.CHRTYPE), None)]), "application/x-tar"),
    ),
    "tar.gz bomb": Case(
        422,
        "zip bomb",
        post_zip(
            lambda s, r: tar_of([(tinfo("z.bin"), b"\0" * (20 * MiB))], "w:gz"), "application/gzip"
        ),
    ),
    "truncated tar.gz": Case(
        422,
        "tar",
        post_zip(
            lambda s, r: _half(tar_of([(tinfo("a.bin"), _LOW_ENTROPY[:100_000])], "w:gz")),
            "application/gzip",
        ),
    ),
    "not an archive": Case(422, "not a zip or tar", post_zip(lambda s, r: b"hello world" * 10)),
    "empty body": Case(422, "empty", post_zip(lambda s, r: b"")),
    "wrong content type": Case(415, "zip or tar", post_zip(lambda s, r: b"x", "text/plain")),
    "multipart without file": Case(
        422, "'file'", lambda c, s, r: c.post(UPLOAD, data={"other": "x"}, files={"f": ("a", b"x")})
    ),
    # --- captures ---
    "no capture inside": Case(
        422, "not a known capture format", post_zip(lambda s, r: zip_of({"readme.txt": b"hi"}))
    ),
    "empty archive": Case(422, "the folder is empty", post_zip(lambda s, r: zip_of({}))),
    "empty capture": Case(
        422, "capture format", post_zip(lambda s, r: broken_capture(r, s, "empty", _empty_capture))
    ),
    "truncated image": Case(
        422,
        "unreadable image",
        post_zip(lambda s, r: broken_capture(r, s, "trunc", _truncate_color)),
    ),
    "NaN pose": Case(422, "NaN", post_zip(lambda s, r: broken_capture(r, s, "nan", _nan_pose))),
    "pose not a rotation": Case(
        422, "rotation", post_zip(lambda s, r: broken_capture(r, s, "skew", _skew_pose))
    ),
    "no valid depth": Case(
        422,
        "no frame has any valid depth",
        post_zip(lambda s, r: broken_capture(r, s, "nodepth", _no_depth)),
    ),
    "colour image as depth": Case(
        422, "16-bit", post_zip(lambda s, r: broken_capture(r, s, "rgbdepth", _rgb_depth))
    ),
    "unknown format option": Case(
        422,
        "unknown capture format",
        post_zip(lambda s, r: zip_folder(s.day1), path=UPLOAD + "?format=kinect9"),
    ),
    "voxel size out of range": Case(
        422,
        "voxel_size_m",
        post_zip(lambda s, r: zip_folder(s.day1), path=UPLOAD + "?voxel_size_m=5"),
    ),
    "upload to unknown space": Case(
        404,
        "no space named 'attic'",
        post_zip(lambda s, r: zip_folder(s.day1), path=f"{API}/spaces/attic/versions"),
    ),
    # --- sizes ---
    "oversize upload (declared)": Case(413, "limited", post_zip(lambda s, r: b"\0" * (5 * MiB))),
    "oversize upload (chunked)": Case(
        413,
        "limited",
        lambda c, s, r: c.post(
            UPLOAD, content=chunks(6 * MiB), headers={"Content-Type": "application/zip"}
        ),
    ),
    "oversize JSON body": Case(
        413,
        "limited",
        lambda c, s, r: c.post(f"{API}/spaces", json={"name": "x", "description": "y" * 2 * MiB}),
    ),
    # --- auth ---
    "wrong token": Case(
        401,
        "invalid bearer token",
        lambda c, s, r: c.get(f"{API}/spaces", headers={"Authorization": "Bearer " + "x" * 30}),
    ),
    "no token": Case(
        401,
        "missing bearer token",
        lambda c, s, r: c.get(f"{API}/spaces", headers={"Authorization": ""}),
    ),
    "basic auth instead of bearer": Case(
        401,
        "bearer",
        lambda c, s, r: c.get(f"{API}/spaces", headers={"Authorization": "Basic dTpw"}),
    ),
    # --- JSON bodies ---
    "malformed JSON": Case(
        422,
        "JSON decode error",
        lambda c, s, r: c.post(
            f"{API}/spaces", content=b'{"name": "x",', headers={"Content-Type": "application/json"}
        ),
    ),
    "invalid space name": Case(
        422, "name", lambda c, s, r: c.post(f"{API}/spaces", json={"name": "../etc"})
    ),
    "space name too long": Case(
        422, "name", lambda c, s, r: c.post(f"{API}/spaces", json={"name": "a" * 65})
    ),
    "duplicate space (case)": Case(
        409, "already exists", lambda c, s, r: c.post(f"{API}/spaces", json={"name": "HOME"})
    ),
    "unknown field": Case(
        422, "extra", lambda c, s, r: c.post(f"{API}/spaces", json={"name": "ok", "owner": "me"})
    ),
    "description not a string": Case(
        422,
        "description",
        lambda c, s, r: c.post(f"{API}/spaces", json={"name": "ok", "description": 3}),
    ),
    # --- names in paths ---
    "bad space name in path": Case(
        422, "invalid space name", lambda c, s, r: c.get(f"{API}/spaces/.hidden")
    ),
    "unknown space": Case(404, "no space named", lambda c, s, r: c.get(f"{API}/spaces/attic")),
    "delete unknown space": Case(
        404, "no space named", lambda c, s, r: c.delete(f"{API}/spaces/attic")
    ),
    "unknown version": Case(
        404, "no version 'v999'", lambda c, s, r: c.get(f"{API}/spaces/home/versions/v999")
    ),
    "malformed version": Case(
        422, "vNNN", lambda c, s, r: c.get(f"{API}/spaces/home/versions/vx1")
    ),
    "delete unknown version": Case(
        404, "no version", lambda c, s, r: c.delete(f"{API}/spaces/home/versions/v042")
    ),
    "unknown job": Case(404, "no job", lambda c, s, r: c.get(f"{API}/jobs/0123")),
    "cancel unknown job": Case(404, "no job", lambda c, s, r: c.post(f"{API}/jobs/0123/cancel")),
    "events of unknown job": Case(404, "no job", lambda c, s, r: c.get(f"{API}/jobs/0123/events")),
    # --- objects and actions ---
    "unknown object": Case(404, "no object 'sofa:9'", lambda c, s, r: c.get(f"{OBJECTS}/sofa:9")),
    "rename unknown object": Case(
        404,
        "no object 'sofa:9'",
        lambda c, s, r: c.post(f"{OBJECTS}/sofa:9/rename", json={"name": "x"}),
    ),
    "merge across versions": Case(
        409,
        "one version",
        lambda c, s, r: c.post(f"{OBJECTS}/merge", json={"keys": ["tv:0", "potted plant:0"]}),
    ),
    "merge a key twice": Case(
        422, "twice", lambda c, s, r: c.post(f"{OBJECTS}/merge", json={"keys": ["tv:0", "tv:0"]})
    ),
    "merge one object": Case(
        422, "keys", lambda c, s, r: c.post(f"{OBJECTS}/merge", json={"keys": ["tv:0"]})
    ),
    "merge a wall": Case(
        422, "stuff", lambda c, s, r: c.post(f"{OBJECTS}/merge", json={"keys": ["tv:0", "wall:0"]})
    ),
    "merge keys not a list": Case(
        422, "keys", lambda c, s, r: c.post(f"{OBJECTS}/merge", json={"keys": "tv:0"})
    ),
    "rename to blank": Case(
        422, "name", lambda c, s, r: c.post(f"{OBJECTS}/tv:0/rename", json={"name": "   "})
    ),
    "rename with control chars": Case(
        422, "name", lambda c, s, r: c.post(f"{OBJECTS}/tv:0/rename", json={"name": "a\nb"})
    ),
    "rename without body": Case(422, "body", lambda c, s, r: c.post(f"{OBJECTS}/tv:0/rename")),
    "forget an object not remembered": Case(
        409, "not remembered", lambda c, s, r: c.post(f"{OBJECTS}/tv:0/forget")
    ),
    "undo without a label id": Case(422, "label_id", lambda c, s, r: c.post(f"{OBJECTS}/undo")),
    "undo unknown action": Case(
        404, "no action 4242", lambda c, s, r: c.post(f"{OBJECTS}/undo", json={"label_id": 4242})
    ),
    # --- meshes and search ---
    "heat map without text": Case(
        422, "text", lambda c, s, r: c.get(f"{API}/spaces/home/versions/v000/mesh?color=heat")
    ),
    "unknown mesh format": Case(
        422, "format", lambda c, s, r: c.get(f"{API}/spaces/home/versions/v000/mesh?format=obj")
    ),
    "unknown colouring": Case(
        422, "color", lambda c, s, r: c.get(f"{API}/spaces/home/versions/v000/mesh?color=rainbow")
    ),
    "mesh of unknown object": Case(
        404, "no object", lambda c, s, r: c.get(f"{OBJECTS}/sofa:9/mesh")
    ),
    "empty search text": Case(
        422, "text", lambda c, s, r: c.get(f"{API}/spaces/home/versions/v000/search?text=")
    ),
    "search top_k 0": Case(
        422,
        "top_k",
        lambda c, s, r: c.get(f"{API}/spaces/home/versions/v000/search?text=tv&top_k=0"),
    ),
    "search of unknown version": Case(
        404,
        "no version",
        lambda c, s, r: c.get(f"{API}/spaces/home/versions/v007/search/relevance?text=tv"),
    ),
    "diff with unknown base": Case(
        404, "no version", lambda c, s, r: c.get(f"{API}/spaces/home/diff?base=v009")
    ),
    "unknown route": Case(404, "Not Found", lambda c, s, r: c.get(f"{API}/nothing-here")),
    "wrong method": Case(405, "Method Not Allowed", lambda c, s, r: c.put(f"{API}/spaces")),
}


@pytest.mark.parametrize("name", list(CASES))
def test_bad_input_is_refused_and_changes_nothing(env, name):
    client, data, synth, root = env
    case = CASES[name]
    before = snapshot(data)
    r = case.request(client, synth, root)
    assert r.status_code == case.status, (name, r.status_code, r.text[:500])
    body = r.json()
    assert set(body) == {"error", "detail"}, body
    assert case.fragment.lower() in str(body["detail"]).lower(), (name, body)
    assert "Traceback" not in r.text and 'File "' not in r.text
    assert snapshot(data) == before, name


def test_there_are_enough_cases():
    assert len(CASES) >= 30


def test_an_unexpected_error_is_a_500_without_a_trace(env, monkeypatch):
    client = env[0]

    def boom(*a, **k):
        raise RuntimeError("secret internal detail")

    monkeypatch.setattr(client.app.state.ctx.store, "list_spaces", boom)
    r = client.get(f"{API}/spaces", headers=AUTH)
    assert r.status_code == 500
    assert r.json() == {
        "error": "InternalError",
        "detail": "internal server error (details are in the server log)",
    }
