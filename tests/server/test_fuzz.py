"""Attack run (in-process, nothing leaves the machine): every route with malformed ids,
numbers at and past their limits, malformed and hostile bodies, hostile archives and images,
captures with impossible cameras. Each of the several hundred requests must be answered with
a 4xx and a JSON message (never a 5xx, never a server path), and the store must be unchanged
after each group."""

from __future__ import annotations

import io
import shutil
import struct
import tarfile
import zipfile
import zlib
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from server_helpers import API, client_for, copy_data, snapshot, zip_folder

MiB = 1 << 20
LIMITS = {"max_upload_bytes": 4 * MiB, "max_extract_bytes": 8 * MiB, "max_members": 500}

HOME = "/spaces/home"
V0 = f"{HOME}/versions/v000"

# Path templates of every route that takes ids, with a body that is valid when one is needed.
ROUTES: list[tuple[str, str, dict | None]] = [
    ("GET", "/spaces/{space}", None),
    ("DELETE", "/spaces/{space}", None),
    ("GET", "/spaces/{space}/versions", None),
    ("GET", "/spaces/{space}/versions/{version}", None),
    ("DELETE", "/spaces/{space}/versions/{version}", None),
    ("GET", "/spaces/{space}/versions/{version}/objects", None),
    ("GET", "/spaces/{space}/versions/{version}/objects/{key}", None),
    ("POST", "/spaces/{space}/versions/{version}/objects/{key}/rename", {"name": "x"}),
    ("POST", "/spaces/{space}/versions/{version}/objects/{key}/remember", None),
    ("POST", "/spaces/{space}/versions/{version}/objects/{key}/forget", None),
    ("GET", "/spaces/{space}/versions/{version}/objects/{key}/mesh", None),
    ("POST", "/spaces/{space}/versions/{version}/objects/merge", {"keys": ["tv:0", "vase:0"]}),
    ("POST", "/spaces/{space}/versions/{version}/objects/undo", {"label_id": 1}),
    ("GET", "/spaces/{space}/versions/{version}/labels", None),
    ("GET", "/spaces/{space}/versions/{version}/mesh", None),
    ("GET", "/spaces/{space}/versions/{version}/search?text=tv", None),
    ("GET", "/spaces/{space}/versions/{version}/search/relevance?text=tv", None),
    ("GET", "/spaces/{space}/versions/{version}/search/mesh?text=tv", None),
    ("GET", "/spaces/{space}/versions/{version}/missing/mesh", None),
    ("GET", "/spaces/{space}/diff?base=v000&version={version}", None),
    ("GET", "/spaces/{space}/diff?base={version}", None),
    ("POST", "/spaces/{space}/learn", None),
    ("GET", "/spaces/{space}/model", None),
    ("GET", "/jobs/{job}", None),
    ("POST", "/jobs/{job}/cancel", None),
    ("GET", "/jobs/{job}/events", None),
]

# Ids that name nothing (none may resolve to the real home / v000 / tv:0).
BAD = {
    "space": [
        ".hidden",
        "a" * 300,
        "sp%00ce",
        "sp ace",
        "%2e%2e",
        "attic",
        "home%0a",
        "%ff%fe",
    ],
    "version": [
        "99999999999999999999",
        "9223372036854775808",
        "9223372036854775807",
        "v99999999999999999999",
        "9" * 5000,
        "-1",
        "v-1",
        "1e9",
        "vx1",
        "latest1",
        "0x10",
        "%d9%a3",  # an Arabic-Indic digit: isdigit(), not ASCII
        "v" + "0" * 30 + "9" * 25,
        "v%00",
    ],
    "key": [
        "sofa:9",
        "tv:99999999999999999999",
        "x" * 2000,
        "tv%3A0%00",
        "%2e%2e",
    ],
    "job": ["0" * 1000, "%2e%2e", "x%00", "f" * 32],
}
GOOD = {"space": "home", "version": "v000", "key": "tv:0", "job": "0" * 32}


def route_cases() -> list[tuple[str, str, dict | None]]:
    cases = []
    for method, template, body in ROUTES:
        for field, bad_ids in BAD.items():
            if "{" + field + "}" not in template:
                continue
            for bad in bad_ids:
                ids = {**GOOD, field: bad}
                cases.append((method, template.format(**ids), body))
    return cases


def query_cases() -> list[tuple[str, str, dict | None]]:
    """Numbers and strings at and past their limits on real ids."""
    out: list[tuple[str, str, dict | None]] = []
    for top_k in ("0", "-1", "1001", "1" + "0" * 30, "nan", "1.5", "abc", ""):
        out.append(("GET", f"{V0}/search?text=tv&top_k={top_k}", None))
    for text in ("", "x" * 501, "%00" * 600):
        for rel in ("search", "search/relevance", "search/mesh"):
            out.append(("GET", f"{V0}/{rel}?text={text}", None))
    for q in (
        "format=obj",
        "format=",
        "format=glb%00",
        "color=rainbow",
        "color=heat",
        "color=heat&text=",
        "color=heat&text=" + "y" * 501,
    ):
        out.append(("GET", f"{V0}/mesh?{q}", None))
        out.append(("GET", f"{V0}/objects/tv:0/mesh?{q}", None))
    for q in ("min_voxels=-1", "min_voxels=abc", "stuff=maybe", "remembered=2"):
        out.append(("GET", f"{V0}/objects?{q}", None))
    out.append(("GET", f"{V0}/labels?include_undone=sometimes", None))
    for q in ("state=bogus", "space=..", "space=" + "s" * 300):
        out.append(("GET", f"/jobs?{q}", None))
    for base in ("v009", "99999999999999999999", "", "v000&version=v000", "v001&version=v000"):
        out.append(("GET", f"{HOME}/diff?base={base}", None))
    out.append(("GET", f"{HOME}/diff", None))
    for base in ("99999999999999999999", "v009", "x"):
        out.append(("GET", f"{HOME}/versions/v001/missing/mesh?base={base}", None))
    # Upload options: refused before the body is read.
    for q in (
        "voxel_size_m=nan",
        "voxel_size_m=inf",
        "voxel_size_m=-1",
        "voxel_size_m=0",
        "voxel_size_m=1e308",
        "voxel_size_m=abc",
        "stride=0",
        "stride=-1",
        "stride=1" + "0" * 30,
        "max_frames=0",
        "max_frames=-5",
        "max_depth_m=0",
        "max_depth_m=-inf",
        "max_depth_m=nan",
        "min_confidence=-1",
        "min_confidence=256",
        "color_scale=0",
        "color_scale=5",
        "color_scale=nan",
        "format=kinect9",
        "format=..%2F7scenes",
        "filename=" + "f" * 300,
        *(
            f"{field}={value}"
            for field in ("intrinsics", "color_intrinsics")
            for value in (
                "0,0,0,0",
                "nan,525,320,240",
                "525,525,320",
                "-525,525,320,240",
                "a,b,c,d",
                "1e400,525,320,240",
                "inf,525,320,240",
                "",
                "525;525;320;240",
                "1" * 300,
            )
        ),
    ):
        out.append(("UPLOAD", f"{HOME}/versions?{q}", None))
    return out


def body_cases() -> list[tuple[str, str, object]]:
    """Malformed JSON and hostile values in every JSON body."""
    raw = [
        b"{",
        b"[]",
        b"null",
        b'"text"',
        b"[" * 100_000,
        b'{"a": ' * 10_000,
        b"\xff\xfe\x00{",
        b'{"name": "x", "name": "y", "name": ' + b'"z' * 1000,
    ]
    out: list[tuple[str, str, object]] = []
    posts = [
        "/spaces",
        f"{V0}/objects/tv:0/rename",
        f"{V0}/objects/merge",
        f"{V0}/objects/undo",
        f"{HOME}/learn",
    ]
    for path in posts:
        for body in raw:
            out.append(("RAW", path, body))
    values = [
        ("/spaces", {"name": "a" * 10_000}),
        ("/spaces", {"name": ""}),
        ("/spaces", {"name": None}),
        ("/spaces", {"name": "\ud800bad"}),
        ("/spaces", {"name": "ok\x00"}),
        ("/spaces", {"name": "ok", "description": "\udfff"}),
        ("/spaces", {"name": "ok", "description": ["list"]}),
        ("/spaces", {"name": 12}),
        ("/spaces", ["home"]),
        (f"{V0}/objects/tv:0/rename", {"name": "\ud800"}),
        (f"{V0}/objects/tv:0/rename", {"name": "x" * 10_000}),
        (f"{V0}/objects/tv:0/rename", {"name": 5}),
        (f"{V0}/objects/tv:0/rename", {"name": "ok", "extra": 1}),
        (f"{V0}/objects/tv:0/remember", {"label": "\ud800"}),
        (f"{V0}/objects/tv:0/remember", {"label": ""}),
        (f"{V0}/objects/merge", {"keys": ["tv:0"] * 257}),
        (f"{V0}/objects/merge", {"keys": [1, 2]}),
        (f"{V0}/objects/merge", {"keys": ["tv:0", "x" * 10_000]}),
        (f"{V0}/objects/merge", {"keys": ["tv:0", "\ud800"]}),
        (f"{V0}/objects/merge", {"keys": ["tv:0", "vase:0"], "name": "\x07"}),
        (f"{V0}/objects/undo", {"label_id": 10**30}),
        (f"{V0}/objects/undo", {"label_id": 2**63}),
        (f"{V0}/objects/undo", {"label_id": 2**63 - 1}),
        (f"{V0}/objects/undo", {"label_id": -1}),
        (f"{V0}/objects/undo", {"label_id": 0}),
        (f"{V0}/objects/undo", {"label_id": 1.5}),
        (f"{V0}/objects/undo", {"label_id": True}),
        (f"{V0}/objects/undo", {"label_id": "1"}),
        (f"{V0}/objects/undo", {}),
        (f"{HOME}/learn", {"max_epochs": 0}),
        (f"{HOME}/learn", {"max_epochs": 10**30}),
        (f"{HOME}/learn", {"time_budget_s": -1}),
        (f"{HOME}/learn", {"versions": ["v99999999999999999999"]}),
        (f"{HOME}/learn", {"versions": ["9" * 5000]}),
        (f"{HOME}/learn", {"versions": "v000"}),
        (f"{HOME}/learn", {"versions": ["v000"] * 1001}),
        (f"{HOME}/learn", {"bogus": 1}),
        (f"{HOME}/learn", {}),  # nothing remembered yet: 409
    ]
    out += [("JSON", path, body) for path, body in values]
    out += [("NAN", f"{HOME}/learn", b'{"time_budget_s": NaN}')]
    out += [("NAN", f"{HOME}/learn", b'{"time_budget_s": Infinity}')]
    out += [("CHUNKED", path, 2 * MiB) for path in posts]
    out += [("TEXT", path, b'{"name": "x"}') for path in posts]
    return out


# --- hostile archives and images -----------------------------------------------------------


def zip_of(entries: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in entries.items():
            zf.writestr(zipfile.ZipInfo(name), data)
    return buf.getvalue()


def tar_of(entries: dict[str, bytes], fmt=tarfile.GNU_FORMAT, mode: str = "w") -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode=mode, format=fmt) as tf:
        for name, data in entries.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tf.addfile(info, io.BytesIO(data))
    return buf.getvalue()


def png_header_only(width: int, height: int, *, bit_depth: int = 16, color_type: int = 0) -> bytes:
    """A PNG whose header claims ``width x height`` (its data is one tiny zlib stream)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (
            struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
        )

    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, color_type, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(b"\0" * 64))
        + chunk(b"IEND", b"")
    )


def png_of(width: int, height: int, dtype=np.uint16) -> bytes:
    """A real PNG of zeros (compresses to almost nothing)."""
    buf = io.BytesIO()
    Image.fromarray(np.zeros((height, width), dtype)).save(buf, format="PNG")
    return buf.getvalue()


N_FRAMES = 3


def small_capture(root: Path, synth, name: str, change: Callable[[Path], None] | None) -> bytes:
    """A zip of the first frames of day 1 (a 7-Scenes capture), changed by ``change``."""
    folder = root / name
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    shutil.copy(synth.day1 / "camera-intrinsics.txt", folder)
    for i in range(N_FRAMES):
        for part in ("color.png", "depth.png", "pose.txt"):
            shutil.copy(synth.day1 / f"frame-{i:06d}.{part}", folder)
    if change is not None:
        change(folder)
    return zip_folder(folder)


def _K(text: str) -> Callable[[Path], None]:
    return lambda f: (f / "camera-intrinsics.txt").write_text(text)


def _half_depth(frames: range) -> Callable[[Path], None]:
    def change(f: Path) -> None:
        for i in frames:
            p = f / f"frame-{i:06d}.depth.png"
            d = np.asarray(Image.open(p))
            Image.fromarray(np.ascontiguousarray(d[::2, ::2])).save(p)

    return change


def _replace(name: str, data: bytes) -> Callable[[Path], None]:
    return lambda f: (f / name).write_bytes(data)


def _colour_k(text: str) -> Callable[[Path], None]:
    return lambda f: (f / "color-intrinsics.txt").write_text(text)


CAPTURES: dict[str, tuple[str, Callable[[Path], None]]] = {
    "all-zero intrinsics": ("focal length must be > 0", _K("0 0 0\n0 0 0\n0 0 1\n")),
    "NaN intrinsics": ("NaN or inf", _K("nan 0 80\n0 nan 60\n0 0 1\n")),
    "negative focal length": (
        "focal length must be > 0",
        _K("-138.56 0 79.5\n0 138.56 59.5\n0 0 1\n"),
    ),
    "inf intrinsics": ("NaN or inf", _K("inf 0 79.5\n0 138.56 59.5\n0 0 1\n")),
    "principal point outside": ("principal point", _K("138.56 0 400\n0 138.56 59.5\n0 0 1\n")),
    "intrinsics of another resolution": ("principal point", _K("277 0 159\n0 277 119\n0 0 1\n")),
    "colour intrinsics all zero": (
        "colour camera's focal length",
        _colour_k("0 0 0\n0 0 0\n0 0 1\n"),
    ),
    "one depth image at half size": ("principal point", _half_depth(range(1, 2))),
    "every depth image at half size": ("principal point", _half_depth(range(N_FRAMES))),
    "intrinsics not numbers": ("not a numeric matrix", _K("a b c\nd e f\ng h i\n")),
    "intrinsics 2x2": ("expected 3x3", _K("1 0\n0 1\n")),
    "huge pose file": ("over the limit", _replace("frame-000001.pose.txt", b"1 " * 100_000)),
    "pose not UTF-8": ("not UTF-8", _replace("frame-000001.pose.txt", b"\xff\xfe\x00\x01" * 4)),
    "30000 x 30000 depth PNG": (
        "exceeds limit",
        _replace("frame-000001.depth.png", png_header_only(30000, 30000)),
    ),
    "12000 x 12000 depth PNG": (
        "over the limit",
        _replace("frame-000001.depth.png", png_of(12000, 12000)),
    ),
    "4097 x 3073 depth PNG": (
        "over the limit",
        _replace("frame-000001.depth.png", png_header_only(4097, 3073)),
    ),
    "30000 x 30000 colour PNG": (
        "exceeds limit",
        _replace(
            "frame-000002.color.png", png_header_only(30000, 30000, bit_depth=8, color_type=2)
        ),
    ),
    "empty depth PNG": ("unreadable image", _replace("frame-000000.depth.png", b"")),
    "JPEG bytes as depth PNG": (
        "unreadable image",
        _replace("frame-000000.depth.png", b"\xff\xd8\xff\xe0" + b"\0" * 100),
    ),
    "PNG with a bad CRC": (
        "unreadable image",
        _replace(
            "frame-000000.depth.png", png_of(160, 120)[:30] + b"\0\0\0\0" + png_of(160, 120)[34:]
        ),
    ),
    "8-bit depth": ("16-bit", _replace("frame-000000.depth.png", png_of(160, 120, np.uint8))),
    "16-bit colour": (
        "expected a colour image",
        _replace("frame-000000.color.png", png_of(160, 120, np.uint16)),
    ),
    "1 x 1 depth": ("principal point", _replace("frame-000000.depth.png", png_of(1, 1))),
}

LONG = "d" * 40
ARCHIVES: dict[str, tuple[str, Callable[[], bytes]]] = {
    "zip member name of 256 bytes": ("longer than 255 bytes", lambda: zip_of({"n" * 256: b"x"})),
    "zip member name of 300 multi-byte characters": (
        "longer than 255 bytes",
        lambda: zip_of({"é" * 150: b"x"}),
    ),
    "zip path of 120 nested 40-character folders": (
        "longer than 1024 bytes",
        lambda: zip_of({"/".join([LONG] * 120) + "/f": b"x"}),
    ),
    "zip path 40 folders deep": ("deeper than 32", lambda: zip_of({"a/" * 40 + "f": b"x"})),
    "tar member name of 256 bytes": ("longer than 255 bytes", lambda: tar_of({"n" * 256: b"x"})),
    "tar path of 120 nested 40-character folders": (
        "longer than 1024 bytes",
        lambda: tar_of({"/".join([LONG] * 120) + "/f": b"x"}),
    ),
    "pax tar with a 5000-byte name": (
        "longer than 255 bytes",
        lambda: tar_of({"p" * 5000: b"x"}, fmt=tarfile.PAX_FORMAT),
    ),
    "tar.gz with a long path": (
        "longer than 1024 bytes",
        lambda: tar_of({"/".join([LONG] * 120): b"x"}, mode="w:gz"),
    ),
    "zip of 600 entries": (
        "more than 500 entries",
        lambda: zip_of({f"f{i}": b"" for i in range(600)}),
    ),
    "zip with the same name twice": ("twice", lambda: _dup_zip()),
    "zip with a file and a folder of one name": ("twice", lambda: zip_of({"a": b"x", "a/b": b"y"})),
    "zip with a 12000 x 12000 PNG only": (
        "not a known capture format",
        lambda: zip_of({"big.png": png_of(12000, 12000)}),
    ),
    "gzip garbage": ("corrupt", lambda: b"\x1f\x8b\x08\x00" + b"\x55" * 500),
    "bzip2 garbage": ("corrupt", lambda: b"BZh9" + b"\x55" * 500),
    "xz garbage": ("corrupt", lambda: b"\xfd7zXZ\x00" + b"\x55" * 500),
    "zip whose entry lies about its size": ("corrupt", lambda: _lying_zip()),
    "tar whose header claims 10 GB": ("zip bomb", lambda: _huge_tar_header()),
    "zip with an encrypted-flag entry": ("encrypted", lambda: _encrypted_flag_zip()),
}


def _dup_zip() -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("same", b"1")
        with pytest.warns(UserWarning):
            zf.writestr("same", b"2")
    return buf.getvalue()


def _lying_zip() -> bytes:
    data = bytearray(zip_of({"a.bin": b"\0" * 100_000}))
    # The central directory's uncompressed size says 10 bytes (offset 24 in its record).
    cd = data.rfind(b"PK\x01\x02")
    data[cd + 24 : cd + 28] = struct.pack("<I", 10)
    return bytes(data)


def _huge_tar_header() -> bytes:
    info = tarfile.TarInfo("big.bin")
    info.size = 10 << 30
    return info.tobuf(format=tarfile.GNU_FORMAT) + b"\0" * 1024


def _encrypted_flag_zip() -> bytes:
    data = bytearray(zip_of({"a.txt": b"hello" * 100}))
    data[6] |= 1  # local header's general-purpose flag: encrypted
    cd = data.rfind(b"PK\x01\x02")
    data[cd + 8] |= 1
    return bytes(data)


MULTIPART = [
    ("two files", {"file": ("a.zip", b"PK\x05\x06" + b"\0" * 18), "file2": ("b.zip", b"x")}),
    ("traversal file name", {"file": ("../../etc/passwd", b"not an archive")}),
    ("empty file", {"file": ("a.zip", b"")}),
]


# --- the run --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def env(synth, seeded, tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz")
    data = copy_data(seeded, root / "data")
    with client_for(synth, data, **LIMITS) as client:
        yield client, data, synth, root


def send(client, kind: str, path: str, body) -> object:
    url = API + path
    if kind == "UPLOAD":
        return client.post(url, content=b"PK\x05\x06" + b"\0" * 18, headers=_ZIP)
    if kind == "RAW" or kind == "NAN":
        return client.post(url, content=body, headers={"Content-Type": "application/json"})
    if kind == "JSON":
        import json

        text = json.dumps(body)  # lone surrogates are escaped (\\ud800), as a hostile client would
        return client.post(url, content=text.encode(), headers={"Content-Type": "application/json"})
    if kind == "CHUNKED":

        def chunks():
            yield b'{"name": "x", "description": "'
            for _ in range(body // (64 * 1024)):
                yield b"y" * (64 * 1024)
            yield b'"}'

        return client.post(url, content=chunks(), headers={"Content-Type": "application/json"})
    if kind == "TEXT":
        return client.post(url, content=body, headers={"Content-Type": "text/plain"})
    return client.request(kind, url, json=body)


_ZIP = {"Content-Type": "application/zip"}


def check(r, data: Path, what: str) -> str | None:
    """Why the response is not a proper refusal, or None."""
    if not 400 <= r.status_code < 500:
        return f"{what}: {r.status_code} {r.text[:300]}"
    try:
        body = r.json()
    except ValueError:
        return f"{what}: not JSON: {r.text[:200]}"
    if set(body) != {"error", "detail"} or not str(body["detail"]).strip():
        return f"{what}: no message: {body}"
    for secret in (str(data), str(data.resolve()), str(Path.home()), "/tmp/"):
        if secret in r.text:
            return f"{what}: the message shows a server path: {body['detail'][:300]}"
    if "Traceback" in r.text:
        return f"{what}: a traceback"
    return None


def run_group(env, requests: list) -> None:
    """Send each ``(what, send[, fragment])``; every answer must be a refusal (with
    ``fragment`` in its message, if given), and the store unchanged after the group."""
    data = env[1]
    before = snapshot(data)
    problems = []
    for what, fn, *fragment in requests:
        r = fn()
        problem = check(r, data, what)
        if problem is None and fragment and fragment[0].lower() not in r.text.lower():
            problem = f"{what}: expected {fragment[0]!r} in {r.text[:300]}"
        if problem:
            problems.append(problem)
    assert not problems, "\n".join(problems)
    assert snapshot(data) == before


def test_every_route_with_malformed_ids(env):
    client = env[0]
    cases = route_cases()
    run_group(
        env, [(f"{m} {p[:120]}", lambda m=m, p=p, b=b: send(client, m, p, b)) for m, p, b in cases]
    )


def test_numbers_and_strings_at_the_limits(env):
    client = env[0]
    cases = query_cases()
    run_group(
        env, [(f"{m} {p[:120]}", lambda m=m, p=p, b=b: send(client, m, p, b)) for m, p, b in cases]
    )


def test_malformed_and_hostile_bodies(env):
    client = env[0]
    cases = body_cases()
    run_group(
        env,
        [
            (f"{k} {p} {str(b)[:60]}", lambda k=k, p=p, b=b: send(client, k, p, b))
            for k, p, b in cases
        ],
    )


def test_hostile_archives_and_multipart(env):
    client = env[0]
    url = f"{API}{HOME}/versions"
    requests = [
        (name, lambda make=make: client.post(url, content=make(), headers=_ZIP), fragment)
        for name, (fragment, make) in ARCHIVES.items()
    ]
    requests += [
        (name, lambda files=files: client.post(url, files=files)) for name, files in MULTIPART
    ]
    requests.append(
        (
            "multipart without boundary",
            lambda: client.post(
                url, content=b"--x\r\n", headers={"Content-Type": "multipart/form-data"}
            ),
        )
    )
    run_group(env, requests)


def test_captures_with_hostile_images_and_impossible_cameras(env):
    client, _, synth, root = env
    url = f"{API}{HOME}/versions"
    requests = [
        (
            name,
            lambda name=name, change=change: client.post(
                url,
                content=small_capture(root, synth, name.replace(" ", "-"), change),
                headers=_ZIP,
            ),
            fragment,
        )
        for name, (fragment, change) in CAPTURES.items()
    ]
    run_group(env, requests)


def test_the_run_is_big_enough():
    n = len(route_cases()) + len(query_cases()) + len(body_cases())
    n += len(ARCHIVES) + len(MULTIPART) + 1 + len(CAPTURES)
    assert n >= 250, n
