"""Search latency with texts never seen before, on the paths users take: the command line
(``insitu query``, a fresh process each time), the Python API (``insitu.spaces.search``,
repeated in one process) and the HTTP API (``GET .../search?text=``, the server's scene
cache), each in its own process, against a searcher built by hand on an open scene (the
in-process floor) and against ``insitu query`` of the main branch's sources (the peer).

Every path gets texts no other has embedded; the scene's class-name negatives are embedded
once, by the first path, into a text cache the later ones share (as a user's later searches
and processes do).

Needs a processed space: ``--data DIR --space NAME`` (e.g. RedKitchen processed with
``insitu process ../shared/data/7scenes-redkitchen --space kitchen --create --encoder bridge:lite0``).
Targets: a new text on an open space p50 <= 20 ms at 4 cm and <= 60 ms at 2 cm (text
embedding included), the first search of a space <= 200 ms, a cold ``insitu query`` <= 2 s.

Usage: ``python benchmarks/search_latency.py --data DIR --space NAME [--peer-src ../main/src]``
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TEXTS = [
    "a chair", "a kettle", "a refrigerator", "a microwave", "a coffee machine", "a sink",
    "a cup", "a bottle", "a cutting board", "a towel", "a trash can", "a pan", "a toaster",
    "things that might be dangerous to babies", "something to drink from", "where to sit",
    "food", "a plant", "a window", "a lamp", "a box", "a bag", "a mug", "a radiator", "a knife",
]  # fmt: skip


def new_texts(path: str) -> list[str]:
    """Texts no earlier path of this run has embedded (the text cache is shared on disk)."""
    return [f"{t} ({path})" for t in TEXTS]


def _ms(seconds: list[float]) -> tuple[float, float]:
    return 1000 * seconds[0], 1000 * statistics.median(seconds[1:])


def child_api(data: str, space: str) -> dict:
    from insitu.spaces import cached_encoder, search
    from insitu.store import Store

    store = Store(data)
    version = store.get_version(space, "latest")
    cached_encoder(version.manifest["encoder"]).encode_text(["warm-up"])  # model loading
    times = []
    for text in new_texts("api"):
        t0 = time.perf_counter()
        search(store, space, text)
        times.append(time.perf_counter() - t0)
    return dict(zip(("first_ms", "p50_ms"), _ms(times), strict=True))


def child_floor(data: str, space: str) -> dict:
    from insitu.query import SceneSearch
    from insitu.spaces import cached_encoder, open_scene
    from insitu.store import Store

    _, scene = open_scene(Store(data), space)
    enc = cached_encoder(scene.encoder_name)
    enc.encode_text(["warm-up"])
    t0 = time.perf_counter()
    searcher = SceneSearch(scene, enc)
    searcher.embed(searcher.negatives)
    setup = time.perf_counter() - t0
    times = []
    for text in new_texts("floor"):
        t0 = time.perf_counter()
        searcher(text)
        times.append(time.perf_counter() - t0)
    return {"setup_ms": 1000 * setup, "p50_ms": 1000 * statistics.median(times)}


def child_server(data: str, space: str) -> dict:
    from fastapi.testclient import TestClient

    from insitu.server import create_app
    from insitu.server.auth import resolve_token
    from insitu.server.settings import ServerSettings
    from insitu.spaces import cached_encoder
    from insitu.store import Store

    settings = ServerSettings(data=data)
    token, _ = resolve_token(settings)
    version = Store(data).get_version(space, "latest")
    # As the server's own searches call it (its device setting is part of the cache key).
    cached_encoder(version.manifest["encoder"], settings.device).encode_text(["warm-up"])
    url = f"/api/v1/spaces/{space}/versions/{version.name}/search"
    times = []
    with TestClient(create_app(settings)) as client:
        client.headers["Authorization"] = f"Bearer {token}"
        for text in new_texts("server"):
            t0 = time.perf_counter()
            r = client.get(url, params={"text": text})
            times.append(time.perf_counter() - t0)
            r.raise_for_status()
    return dict(zip(("first_ms", "p50_ms"), _ms(times), strict=True))


# The console script's entry, reporting the process's peak RSS (kB on Linux) when it exits.
CLI_WITH_RSS = (
    "import atexit, resource, sys\n"
    "atexit.register(lambda: print('maxrss', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,"
    " file=sys.__stderr__))\n"
    "from insitu.cli import main\n"
    "sys.exit(main())\n"
)


def cli_cold(
    src: Path, data: str, space: str, repeat: int, env: dict, tag: str = ""
) -> tuple[float, float]:
    """Median seconds and largest peak RSS (MB) of ``repeat`` cold ``insitu query`` runs."""
    env = env | {"PYTHONPATH": str(src)}
    times, rss = [], []
    with tempfile.TemporaryDirectory() as cwd:  # older versions wrote ./query.glb
        for text in new_texts(f"cli {src}{tag}")[:repeat]:
            t0 = time.perf_counter()
            out = subprocess.run(
                [sys.executable, "-c", CLI_WITH_RSS, "query", "--data", data, space, text, "--json"],
                env=env, check=True, capture_output=True, cwd=cwd, text=True,
            )  # fmt: skip
            times.append(time.perf_counter() - t0)
            rss += [
                int(line.split()[1]) / 1024
                for line in out.stderr.splitlines()
                if line.startswith("maxrss ")
            ]
    return statistics.median(times), max(rss, default=float("nan"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--space", required=True)
    ap.add_argument("--peer-src", type=Path, default=ROOT.parent / "main" / "src")
    ap.add_argument("--repeat", type=int, default=3, help="cold insitu query runs")
    ap.add_argument("--child", choices=("api", "floor", "server"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        run = {"api": child_api, "floor": child_floor, "server": child_server}[args.child]
        print(json.dumps(run(args.data, args.space)))
        return
    # One text cache for the run, empty at its start: the floor embeds the scene's class-name
    # negatives (its set-up), the later paths find them as a user's second search would.
    cache = tempfile.mkdtemp(prefix="insitu-text-cache-")
    env = os.environ | {"PYTHONPATH": str(ROOT / "src"), "INSITU_CACHE": cache}

    def child(name: str) -> dict:
        cmd = [
            sys.executable,
            __file__,
            "--child",
            name,
            "--data",
            args.data,
            "--space",
            args.space,
        ]
        out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout
        return json.loads(out.strip().splitlines()[-1]) | {"load": os.getloadavg()[0]}

    from insitu.store import Store

    v = Store(args.data).get_version(args.space, "latest")
    print(
        f"{args.space}/{v.name}: {v.manifest['counts']['vertices']:,} vertices, "
        f"{v.manifest['voxel_size_m'] * 100:g} cm, {v.manifest['encoder']}; {len(TEXTS)} new texts"
    )
    floor, api, server = child("floor"), child("api"), child("server")
    print(f"floor (SceneSearch on an open scene)  p50 {floor['p50_ms']:6.1f} ms, set-up with an "
          f"empty text cache {floor['setup_ms']:.0f} ms (load {floor['load']:.2f})")  # fmt: skip
    # The targets: a new text in 20 ms at 4 cm, in 60 ms at 2 cm; a first search
    # in 200 ms (stated for 4 cm; held to it at every voxel size).
    cm = v.manifest["voxel_size_m"] * 100
    target = 20 if cm >= 4 else 60 if cm >= 2 else None
    for name, r in (("Python API (spaces.search)", api), ("HTTP API (server)", server)):
        verdict = "no target below 2 cm"
        if target is not None:
            ok = r["p50_ms"] <= target and r["first_ms"] <= 200
            verdict = f"targets {target} / 200 ms: {'met' if ok else 'MISSED'}"
        print(f"{name:<37} p50 {r['p50_ms']:6.1f} ms, first search {r['first_ms']:.0f} ms "
              f"(load {r['load']:.2f}; {cm:g} cm {verdict})")  # fmt: skip
    ours, ours_rss = cli_cold(ROOT / "src", args.data, args.space, args.repeat, env)
    load = os.getloadavg()[0]
    line = (
        f"insitu query, cold process: {ours:.2f} s, peak RSS {ours_rss:.0f} MB "
        f"(load {load:.2f}; target 2 s)"
    )
    if (args.peer_src / "insitu").is_dir():
        peer, peer_rss = cli_cold(args.peer_src, args.data, args.space, args.repeat, env)
        line += (
            f"; peer {args.peer_src}: {peer:.2f} s, {peer_rss:.0f} MB "
            f"(load {os.getloadavg()[0]:.2f}), ratios {ours / peer:.2f} / {ours_rss / peer_rss:.2f}"
        )
    print(line)
    served = cli_with_server(args.data, args.space, args.repeat, env)
    print(
        f"insitu query, cold process, `insitu serve` running: {served:.2f} s "
        f"(load {os.getloadavg()[0]:.2f}; target 2 s; ratio to its own process {served / ours:.2f})"
    )
    shutil.rmtree(cache, ignore_errors=True)


def cli_with_server(data: str, space: str, repeat: int, env: dict) -> float:
    """Cold ``insitu query`` while ``insitu serve`` runs on the data (it asks the server)."""
    import socket
    import urllib.request

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    code = "import sys; from insitu.cli import main; sys.exit(main())"
    serve = subprocess.Popen(
        [sys.executable, "-c", code, "serve", "--data", data, "--port", str(port)],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            try:
                urllib.request.urlopen(f"http://127.0.0.1:{port}/api/v1/health", timeout=1)
                break
            except OSError:
                time.sleep(0.2)
        cli_cold(ROOT / "src", data, space, 1, env, " warm-up")  # the server opens the version
        return cli_cold(ROOT / "src", data, space, repeat, env, " served")[0]
    finally:
        serve.terminate()
        serve.wait(30)


if __name__ == "__main__":
    main()
