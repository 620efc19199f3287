"""Load on a live ``insitu`` server: a burst of concurrent queries while a processing job runs.

Builds a synthetic room (day 1 and day 2), processes both into a data directory, starts a
live uvicorn server on 127.0.0.1 (the test launcher with the test-only oracle encoder for
images, so the numbers measure the server, not a vision model, and the default text model,
MiniLM, for query texts), uploads another capture whose processing spends
``--encode-delay`` s of CPU per frame (like a real encoder; ``--idle-job``: asleep) so that it
runs through the whole burst, and fires ``--clients`` threads x ``--queries`` requests
(search JSON, float16 relevance, object list). Every search sends a text never sent before
(no warm text cache: each one is tokenized and embedded while the others are), so a
thread-unsafe text encoder shows up as errors. Prints errors and latency percentiles (p99
included) with the job running, then the same burst on an idle server for comparison, with
the load average beside each.

    .venv/bin/python benchmarks/server_load.py [--clients 20] [--queries 50]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "server"))

from server_helpers import API, AUTH, zip_folder  # noqa: E402

from insitu.fusion import FusionConfig  # noqa: E402
from insitu.spaces import ProcessOptions, process_capture  # noqa: E402
from insitu.store import Store  # noqa: E402
from insitu.synth import CLASS_NAMES, make_day2, make_room, write_capture  # noqa: E402
from insitu.synth.oracle import OracleEncoder  # noqa: E402

TEXTS = ("tv", "a chair", "teddy bear", "something to sit on", "a vase", "a cup of coffee")


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def build(root: Path, args) -> tuple[Path, Path, Path, Path]:
    room = make_room(4, n_objects=10)
    room2, changes = make_day2(room, 5, n_moved=1, n_removed=1, n_added=1)
    size = {"n_frames": args.frames, "width": args.width, "height": args.height, "seed": 4}
    day1 = write_capture(room, root / "day1", **size)
    day2 = write_capture(room2, root / "day2", changes=changes, **size)
    vocab = root / "classes.txt"
    stuff = ("floor", "wall", "ceiling")
    vocab.write_text("\n".join(n + (" [stuff]" if n in stuff else "") for n in CLASS_NAMES))
    data = root / "data"
    enc = OracleEncoder([day1, day2], dim=args.dim)
    opts = ProcessOptions(fusion=FusionConfig(voxel_size_m=args.voxel), vocabulary_file=str(vocab))
    with Store(data) as store:
        store.create_space("home")
        for cap in (day1, day2):
            v = process_capture(store, "home", cap, opts, encoder=enc, progress=False)
            c = v.manifest["counts"]
            print(f"  home/{v.name}: {c['vertices']:,} vertices, {c['objects']} objects")
    return day1, day2, vocab, data


def burst(
    url: str, clients: int, queries: int, tag: str
) -> tuple[dict[str, list[float]], list[str], float]:
    latencies: dict[str, list[float]] = {"search": [], "relevance": [], "objects": []}
    errors: list[str] = []

    def run(i: int) -> None:
        with httpx.Client(base_url=url, headers=AUTH, timeout=60) as c:
            for k in range(queries):
                # A new text each time (tag: one burst's texts are not the next's).
                text = f"{TEXTS[(i + k) % len(TEXTS)]} {tag}{i}-{k}" + " nearby" * (k % 4)
                kind = ("search", "relevance", "objects")[k % 3]
                version = "v000" if (i + k) % 2 else "v001"
                path = {
                    "search": f"/spaces/home/versions/{version}/search",
                    "relevance": f"/spaces/home/versions/{version}/search/relevance",
                    "objects": f"/spaces/home/versions/{version}/objects",
                }[kind]
                t0 = time.perf_counter()
                try:
                    r = c.get(path, params={"text": text} if kind != "objects" else None)
                    if r.status_code != 200:
                        errors.append(f"{r.status_code}: {r.text[:120]}")
                except httpx.HTTPError as exc:
                    errors.append(repr(exc))
                latencies[kind].append(time.perf_counter() - t0)

    t0 = time.perf_counter()
    with ThreadPoolExecutor(clients) as pool:
        list(pool.map(run, range(clients)))
    return latencies, errors, time.perf_counter() - t0


def report(title: str, latencies: dict[str, list[float]], errors: list[str], wall: float) -> None:
    every = sorted(x for v in latencies.values() for x in v)

    def pct(xs: list[float], q: float) -> float:
        return 1000 * xs[min(len(xs) - 1, round(q * (len(xs) - 1)))]

    load = os.getloadavg()[0]
    print(
        f"{title}: {len(every)} requests in {wall:.2f} s ({len(every) / wall:.0f} req/s), "
        f"{len(errors)} errors, p99 {pct(every, 0.99):.0f} ms (load average {load:.2f})"
    )
    print(f"  {'kind':<10} {'n':>5} {'p50 ms':>8} {'p90 ms':>8} {'p99 ms':>8} {'max ms':>8}")
    for kind, xs in [*latencies.items(), ("all", every)]:
        xs = sorted(xs)
        print(
            f"  {kind:<10} {len(xs):>5} {pct(xs, 0.5):>8.1f} {pct(xs, 0.9):>8.1f} "
            f"{pct(xs, 0.99):>8.1f} {1000 * xs[-1]:>8.1f}"
        )
    if errors:
        print("  first errors:", *errors[:5], sep="\n    ")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--clients", type=int, default=20)
    p.add_argument("--queries", type=int, default=50, help="requests per client")
    p.add_argument("--frames", type=int, default=20)
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--voxel", type=float, default=0.04)
    p.add_argument("--dim", type=int, default=64, help="feature width of the oracle encoder")
    p.add_argument("--encode-delay", type=float, default=1.0, help="s per frame of the job")
    p.add_argument(
        "--idle-job", action="store_true", help="the job sleeps that long instead of computing"
    )
    args = p.parse_args()

    with tempfile.TemporaryDirectory(prefix="insitu-load-") as tmp:
        root = Path(tmp)
        print(
            f"building the data ({args.frames} frames {args.width}x{args.height}, "
            f"{args.voxel * 100:g} cm) ..."
        )
        day1, day2, vocab, data = build(root, args)
        port = free_port()
        log = open(root / "server.log", "wb")
        cmd = [
            sys.executable,
            str(REPO / "tests" / "server" / "live_server.py"),
            "--data",
            str(data),
            "--port",
            str(port),
            "--captures",
            f"{day1},{day2}",
            "--vocabulary",
            str(vocab),
            "--voxel",
            str(args.voxel),
            "--encode-delay",
            str(args.encode_delay),
            "--dim",
            str(args.dim),
            "--minilm-text",
            *([] if args.idle_job else ["--busy"]),
        ]
        server = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
        url = f"http://127.0.0.1:{port}{API}"
        try:
            deadline = time.monotonic() + 120
            while True:
                try:
                    if httpx.get(f"{url}/health", timeout=1).status_code == 200:
                        break
                except httpx.TransportError:
                    if time.monotonic() > deadline or server.poll() is not None:
                        raise SystemExit((root / "server.log").read_text()) from None
                    time.sleep(0.2)
            with httpx.Client(base_url=url, headers=AUTH, timeout=60) as c:
                for version in ("v000", "v001"):  # open both versions (not the texts' cache)
                    c.get(f"/spaces/home/versions/{version}/search", params={"text": "warm-up"})
                job = c.post(
                    "/spaces/home/versions",
                    content=zip_folder(day1),
                    headers={"Content-Type": "application/zip"},
                ).json()
                while c.get(f"/jobs/{job['id']}").json()["state"] != "running":
                    time.sleep(0.05)
                lat1, errors1, wall1 = burst(url, 1, args.queries, "a")
                lat, errors, wall = burst(url, args.clients, args.queries, "b")
                state = c.get(f"/jobs/{job['id']}").json()
                report("\nwith a processing job running, one client", lat1, errors1, wall1)
                report(
                    f"\nwith a processing job running ({args.clients} clients x {args.queries})",
                    lat,
                    errors,
                    wall,
                )
                print(
                    f"  job at the end of the burst: {state['state']}, "
                    f"{state['stage']} {state['progress']:.0%}"
                )
                c.post(f"/jobs/{job['id']}/cancel")
                while not c.get(f"/jobs/{job['id']}").json()["finished"]:
                    time.sleep(0.05)
                while c.get("/version").json()["jobs_running"]:
                    time.sleep(0.05)
                lat2, errors2, wall2 = burst(url, args.clients, args.queries, "c")
                report("\nidle server, same burst", lat2, errors2, wall2)
        except Exception:
            log.flush()
            print("server log:\n" + (root / "server.log").read_text()[-12000:], file=sys.stderr)
            raise
        finally:
            server.terminate()
            server.wait(30)
            log.close()
    return 1 if errors or errors1 or errors2 else 0


if __name__ == "__main__":
    sys.exit(main())
