"""Peak extra memory of refused uploads: hostile archives and images sent to the server (in
process, through its ASGI app; nothing leaves the machine), each refused with a 4xx.

For every case the peak resident set size (VmHWM, reset before each request through
/proc/self/clear_refs) is compared with the resident size before it: the extra memory the
refusal cost. The 12000 x 12000 depth PNG is also sent with the pixel limit lifted (the
server as it was before the limit), a peer measured in the same run.

    .venv/bin/python benchmarks/upload_limits.py [--frames 3]

Linux only (/proc). Target: <= 100 MB extra for any refused upload.
"""

from __future__ import annotations

import argparse
import io
import os
import shutil
import sys
import tarfile
import tempfile
import threading
import time
import zipfile
from pathlib import Path

import numpy as np
from PIL import Image

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "server"))

from server_helpers import TinyEncoder, client_for, zip_folder  # noqa: E402
from test_fuzz import png_header_only, png_of  # noqa: E402

from insitu.synth import make_room, write_capture  # noqa: E402

MiB = 1 << 20
UPLOAD = "/api/v1/spaces/home/versions"
ZIP = {"Content-Type": "application/zip"}


def _status_kb(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise RuntimeError(field)


def measure(send) -> tuple[float, int, str, float]:
    """(extra MB at the peak, status, detail, seconds) of one request."""
    import gc

    gc.collect()
    Path("/proc/self/clear_refs").write_text("5")  # reset VmHWM to the current RSS
    before = _status_kb("VmRSS")
    t0 = time.perf_counter()
    r = send()
    wall = time.perf_counter() - t0
    peak = _status_kb("VmHWM")
    detail = (
        r.json().get("detail", "") if r.headers.get("content-type") == "application/json" else ""
    )
    return (peak - before) / 1024, r.status_code, str(detail), wall


def capture_with(root: Path, base: Path, name: str, frames: int, change) -> bytes:
    folder = root / name
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir()
    shutil.copy(base / "camera-intrinsics.txt", folder)
    for i in range(frames):
        for part in ("color.png", "depth.png", "pose.txt"):
            shutil.copy(base / f"frame-{i:06d}.{part}", folder)
    change(folder)
    return zip_folder(folder)


def zip_of(entries) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in entries:
            zf.writestr(name, data)
    return buf.getvalue()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=3, help="frames of the hostile captures")
    args = p.parse_args()
    if not Path("/proc/self/clear_refs").exists():
        raise SystemExit("needs Linux /proc")
    with tempfile.TemporaryDirectory(prefix="insitu-limits-") as tmp:
        root = Path(tmp)
        base = write_capture(
            make_room(4, n_objects=4),
            root / "base",
            n_frames=args.frames,
            width=160,
            height=120,
            seed=4,
        )
        data = root / "data"
        from insitu.store import Store

        with Store(data) as store:
            store.create_space("home")
        big = png_of(12000, 12000)
        cap_w = cap_h = 2048  # the default limit: the largest images accepted
        at_cap = png_of(cap_w, cap_h)

        def depth(png: bytes, index: int = 1):
            return lambda f: (f / f"frame-{index:06d}.depth.png").write_bytes(png)

        def at_cap_then_bad_pose(f: Path) -> None:
            for i in range(args.frames):  # every frame at the cap, colour and depth
                (f / f"frame-{i:06d}.depth.png").write_bytes(at_cap)
                colour = np.zeros((cap_h, cap_w, 3), np.uint8)
                Image.fromarray(colour).save(f / f"frame-{i:06d}.color.png")
            (f / "camera-intrinsics.txt").write_text(
                f"1500 0 {cap_w / 2}\n0 1500 {cap_h / 2}\n0 0 1\n"
            )
            (f / f"frame-{args.frames - 1:06d}.pose.txt").write_text(
                "nan 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n"
            )

        bomb_zip = capture_with(root, base, "bomb12k", args.frames, depth(big))
        cases = {
            "zip (99 KB) with a 12000 x 12000 16-bit depth PNG": bomb_zip,
            "PNG header claiming 30000 x 30000": capture_with(
                root, base, "bomb30k", args.frames, depth(png_header_only(30000, 30000))
            ),
            f"{args.frames} frames of 2048 x 2048 (at the cap), last pose NaN": capture_with(
                root, base, "atcap", args.frames, at_cap_then_bad_pose
            ),
            "zip bomb (1 GiB of zeros)": _zip_bomb(),
            "tar.gz bomb (1 GiB of zeros)": _tar_bomb(),
            "zip of 100 001 empty entries": zip_of((f"f{i}", b"") for i in range(100_001)),
            "zip with a 4900-byte member path": zip_of([("/".join(["d" * 40] * 120), b"x")]),
            "capture with a 60 MB pose file (compressible)": capture_with(
                root,
                base,
                "pose",
                args.frames,
                lambda f: (f / "frame-000001.pose.txt").write_bytes(b"1 " * (30 * MiB)),
            ),
        }
        print(f"{'refused upload':<58} {'size':>9} {'status':>6} {'extra MB':>9} {'s':>6}  load")
        worst = 0.0
        with client_for(
            _Synth(root), data, with_encoder=TinyEncoder(), max_upload_bytes=256 * MiB
        ) as c:
            c.post(UPLOAD, content=zip_folder(base) + b"", headers={"Content-Type": "text/plain"})
            for name, body in cases.items():
                extra, status, detail, wall = measure(
                    lambda body=body: c.post(UPLOAD, content=body, headers=ZIP)
                )
                worst = max(worst, extra)
                print(
                    f"{name:<58} {len(body) / 1024:>7.0f}KB {status:>6} {extra:>9.1f} {wall:>6.2f}  {os.getloadavg()[0]:.2f}"
                )
                print(f"    {detail[:150]}")
            # Two at once (threads): the limits hold per request.
            results = []

            def send() -> None:
                results.append(c.post(UPLOAD, content=bomb_zip, headers=ZIP).status_code)

            def both():
                threads = [threading.Thread(target=send) for _ in range(2)]
                for t in threads:
                    t.start()
                for t in threads:
                    t.join()
                return _Fake(results[-1])

            extra, status, _, wall = measure(both)
            worst = max(worst, extra)
            print(
                f"{'two of the 12000 x 12000 uploads at once':<58} {len(bomb_zip) / 1024:>7.0f}KB {status:>6} {extra:>9.1f} {wall:>6.2f}  {os.getloadavg()[0]:.2f}"
            )
        with client_for(
            _Synth(root), data, with_encoder=TinyEncoder(), max_image_pixels=10**12
        ) as c:
            extra_off, status, detail, wall_off = measure(
                lambda: c.post(UPLOAD, content=bomb_zip, headers=ZIP)
            )
        print(
            f"{'peer: the 12000 x 12000 upload, no pixel limit':<58} {len(bomb_zip) / 1024:>7.0f}KB {status:>6} {extra_off:>9.1f} {wall_off:>6.2f}  {os.getloadavg()[0]:.2f}"
        )
        print(f"    {detail[:150]}")
        print(f"worst refused upload: {worst:.1f} MB extra (target <= 100 MB)")
    return 0 if worst <= 100 else 1


class _Synth:
    """What client_for needs of the test fixtures' Synth (no oracle: nothing is processed)."""

    def __init__(self, root: Path) -> None:
        from insitu.synth import CLASS_NAMES

        self.vocab = root / "classes.txt"
        self.vocab.write_text("\n".join(CLASS_NAMES))
        self.encoder = TinyEncoder()


class _Fake:
    def __init__(self, status: int) -> None:
        self.status_code, self.headers = status, {}

    def json(self) -> dict:
        return {}


def _zip_bomb() -> bytes:
    buf = io.BytesIO()
    block = b"\0" * MiB
    with (
        zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf,
        zf.open("zeros.bin", "w", force_zip64=True) as f,
    ):
        for _ in range(1024):
            f.write(block)
    return buf.getvalue()


def _tar_bomb() -> bytes:
    buf = io.BytesIO()

    class Zeros(io.RawIOBase):
        def __init__(self, n: int) -> None:
            self.left = n

        def readinto(self, b) -> int:
            n = min(len(b), self.left)
            b[:n] = b"\0" * n
            self.left -= n
            return n

    with tarfile.open(fileobj=buf, mode="w:gz") as tf:
        info = tarfile.TarInfo("zeros.bin")
        info.size = 1 << 30
        tf.addfile(info, Zeros(info.size))
    return buf.getvalue()


if __name__ == "__main__":
    sys.exit(main())
