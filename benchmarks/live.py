"""Live capture: how fast a live session fuses RedKitchen frames arriving at sensor rate, and
how long a frame takes from arrival to a mesh delta a viewer can fetch.

The frames are encoded as a device sends them (JPEG colour, 16-bit PNG depth) and handed to
a :class:`insitu.live.session.LiveSession` (no network: the socket's cost is not what is
measured). Three runs, the load average beside each figure (the machine is shared):

1. live, ``bridge:lite0``, 4 cm, frames offered at ``--fps`` (30: the Kinect's rate), the
   feature stride k chosen by the session: fused frames/s, dropped, k, and arrival ->
   mesh-delta latency p50 / p90 (meshing every 0.5 s, in the same process);
2. geometry only (features on the first frame only), frames sent one after another as soon
   as the previous one is fused: frames/s;
3. the peer, measured in the same run: the batch pipeline (encode every frame, then fuse,
   as an upload's processing does) on the same frames: frames/s, and the ratio;
4. search while scanning: run 1 again with a viewer searching the live scene the way the web
   viewer does (``GET .../live/search/heat``: a text, again as soon as the answer came and
   the mesh has moved on): the search's latency p50 / p90 (what a viewer waits for: the
   scene built again from the frames fused since, scoring, the heat of every chunk), the
   scene build alone, and the fused rate meanwhile; beside it the peer, the same text
   searched on the finished scene (a stored version's searcher, scene loaded): p50.

Usage: ``python benchmarks/live.py [--frames 150] [--fps 30] [--voxel 0.04] [--text "a kettle"]``
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import threading
import time
from pathlib import Path

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "7scenes-redkitchen"
COLOR_K = (525.0, 525.0, 314.0, 238.0)  # the README's fitted colour camera


def load() -> str:
    return f"load {os.getloadavg()[0]:.2f}"


def make_session(encoder, vocab, voxel: float, folder: Path, *, stride: int | None):
    from insitu.fusion import FusionConfig
    from insitu.live.protocol import LiveSetup
    from insitu.live.session import LiveConfig, LiveSession
    from insitu.spaces import ProcessOptions

    opts = ProcessOptions(
        encoder=encoder.name, fusion=FusionConfig(voxel_size_m=voxel, depth_max_m=4.0)
    )
    setup = LiveSetup(K_depth=(585.0, 585.0, 320.0, 240.0), K_color=COLOR_K, feature_stride=stride)
    return LiveSession("bench", setup, opts, encoder, vocab, folder, config=LiveConfig())


def p50_p90(values: list[float]) -> tuple[float, float]:
    v = sorted(values)
    return (v[len(v) // 2], v[int(0.9 * len(v))]) if v else (float("nan"), float("nan"))


class Viewer(threading.Thread):
    """Searches a live session as the web viewer does: ``text`` again as soon as the last
    answer came and the mesh has moved on past it."""

    def __init__(self, session, text: str) -> None:
        super().__init__(daemon=True)
        self.session, self.text = session, text
        self.stop = threading.Event()
        self.total_s: list[float] = []
        self.scene_s: list[float] = []
        self.chunks: list[int] = []

    def run(self) -> None:
        from insitu.errors import Conflict

        seq = -1
        while not self.stop.is_set():
            if self.session.mesh.seq <= seq:
                time.sleep(0.02)
                continue
            t0 = time.perf_counter()
            try:
                found = self.session.search(self.text, heat=True)
            except Conflict:  # nothing fused yet
                time.sleep(0.05)
                continue
            self.total_s.append(time.perf_counter() - t0)
            self.scene_s.append(found.scene_s)
            self.chunks.append(len(found.chunks))
            seq = found.seq


def run_live(messages, encoder, vocab, voxel, fps, folder, search: str | None = None) -> dict:
    session = make_session(encoder, vocab, voxel, folder, stride=None)
    viewer = Viewer(session, search) if search else None
    strides = []
    session.attach(
        lambda m: strides.append(session.feature_stride) if m["type"] == "fused" else None
    )
    t0 = time.perf_counter()
    dropped = 0
    if viewer is not None:
        viewer.start()
    for k, data in enumerate(messages):
        wait = t0 + k / fps - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        reply = session.submit(data)
        dropped += reply is not None and reply["type"] == "dropped"
    session.drain()
    elapsed = time.perf_counter() - t0
    time.sleep(session.config.mesh_interval_s * 1.5)  # the last frames' mesh delta
    lat = sorted(session.mesh_latency_s)
    if viewer is not None:
        viewer.stop.set()
        viewer.join()
    out = {
        "fused": session.counts.fused,
        "features": session.counts.with_features,
        "dropped": dropped,
        "fps": session.counts.fused / elapsed,
        "k_median": statistics.median(strides) if strides else None,
        "k_max": max(strides) if strides else None,
        "lat_p50": lat[len(lat) // 2] if lat else float("nan"),
        "lat_p90": lat[int(0.9 * len(lat))] if lat else float("nan"),
        "load": load(),
        "mesh_chunks": statistics.median(n for n, _ in session.mesh.updates),
        "mesh_s": statistics.median(t for _, t in session.mesh.updates),
    }
    if viewer is not None:
        from insitu.query import QueryConfig, SceneSearch

        stored = SceneSearch(session.scene(), encoder, QueryConfig(top_k=1000))
        stored(search)  # the text embedded once, as the live searcher's cache has it
        peer = []
        for _ in range(10):
            t = time.perf_counter()
            stored(search)
            peer.append(time.perf_counter() - t)
        out |= {
            "searches": len(viewer.total_s),
            "search": p50_p90(viewer.total_s),
            "scene": p50_p90(viewer.scene_s),
            "chunks": statistics.median(viewer.chunks) if viewer.chunks else 0,
            "stored_p50": statistics.median(peer),
            "vertices": session.scene().mesh.n_vertices,
        }
    session.discard()
    return out


def run_geometry(messages, encoder, vocab, voxel, folder) -> dict:
    session = make_session(encoder, vocab, voxel, folder, stride=10**9)
    session.submit(messages[0])  # the one frame with features, not timed
    session.drain()
    t0 = time.perf_counter()
    for data in messages[1:]:
        session.submit(data)
        session.drain()
    elapsed = time.perf_counter() - t0
    out = {"fps": (len(messages) - 1) / elapsed, "load": load()}
    session.discard()
    return out


def run_batch(frames, encoder, vocab, voxel) -> dict:
    from insitu.fusion import FusionConfig
    from insitu.models.segment import ZeroShotSegmenter
    from insitu.pipeline import fuse_semantic, semantic_volume

    seg = ZeroShotSegmenter(encoder, vocab)
    vol = semantic_volume(FusionConfig(voxel_size_m=voxel, depth_max_m=4.0), encoder, seg)
    t0 = time.perf_counter()
    fuse_semantic(frames, vol, encoder, seg, progress=False)
    return {"fps": len(frames) / (time.perf_counter() - t0), "load": load()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--voxel", type=float, default=0.04)
    ap.add_argument("--encoder", default="bridge:lite0")
    ap.add_argument("--batch-frames", type=int, default=30, help="frames of the batch peer")
    ap.add_argument("--text", default="a kettle", help="what the viewer searches while scanning")
    ap.add_argument(
        "--search-frames", type=int, default=300, help="frames of the search-while-scanning run"
    )
    args = ap.parse_args()

    from insitu.threads import apply_thread_budget

    apply_thread_budget(None)
    from insitu.capture import CaptureOptions, open_capture
    from insitu.live.client import encode_frame
    from insitu.models.vocabulary import coco_panoptic
    from insitu.spaces import loaded_encoder

    reader = open_capture(DATA, CaptureOptions(max_frames=args.frames, color_intrinsics=COLOR_K))
    frames = list(reader)
    messages = [encode_frame(f) for f in frames]
    encoder, vocab = loaded_encoder(args.encoder), coco_panoptic()
    encoder.encode_image_dense(frames[0].rgb)  # warm up (first call allocates)
    mb = sum(map(len, messages)) / len(messages) / 1e3
    print(
        f"RedKitchen, {len(frames)} frames (640x480, {mb:.0f} kB per frame message), "
        f"{args.encoder}, {args.voxel * 100:g} cm, {os.cpu_count()} CPUs"
    )
    with tempfile.TemporaryDirectory() as tmp:
        live = run_live(messages, encoder, vocab, args.voxel, args.fps, Path(tmp))
        print(
            f"live, offered {args.fps:g} fps: fused {live['fps']:.1f} frames/s "
            f"({live['fused']} fused, {live['dropped']} dropped, {live['features']} with "
            f"features; feature stride k median {live['k_median']}, max {live['k_max']}) "
            f"({live['load']})"
        )
        print(
            f"arrival -> mesh delta: p50 {1000 * live['lat_p50']:.0f} ms, "
            f"p90 {1000 * live['lat_p90']:.0f} ms; a mesh update: {live['mesh_chunks']} chunks "
            f"in {1000 * live['mesh_s']:.0f} ms (medians) ({live['load']})"
        )
        geo = run_geometry(messages, encoder, vocab, args.voxel, Path(tmp))
        print(f"geometry only (decode + fuse + record): {geo['fps']:.1f} frames/s ({geo['load']})")
    batch = run_batch(frames[: args.batch_frames], encoder, vocab, args.voxel)
    print(
        f"peer: batch pipeline, features on every frame: {batch['fps']:.1f} frames/s "
        f"({batch['load']}); live/batch = {live['fps'] / batch['fps']:.1f}x, "
        f"geometry/batch = {geo['fps'] / batch['fps']:.1f}x"
    )
    if args.search_frames > len(messages):
        more = CaptureOptions(max_frames=args.search_frames, color_intrinsics=COLOR_K)
        messages += [encode_frame(f) for f in list(open_capture(DATA, more))[len(messages) :]]
    messages = messages[: args.search_frames]
    with tempfile.TemporaryDirectory() as tmp:
        s = run_live(messages, encoder, vocab, args.voxel, args.fps, Path(tmp), search=args.text)
    ms = lambda pair: f"p50 {1000 * pair[0]:.0f} ms, p90 {1000 * pair[1]:.0f} ms"  # noqa: E731
    print(
        f"search while scanning, {len(messages)} frames offered ({args.text!r}, "
        f"{s['searches']} searches, {s['chunks']:.0f} "
        f"chunks painted, final scene {s['vertices']} vertices): {ms(s['search'])}; of which "
        f"waiting for the scene (built again): {ms(s['scene'])}; fused meanwhile {s['fps']:.1f} frames/s "
        f"(k median {s['k_median']}, {s['dropped']} dropped) ({s['load']})"
    )
    print(
        f"peer: the same text on the finished scene (a stored version's search): "
        f"p50 {1000 * s['stored_p50']:.1f} ms; live/stored = {s['search'][0] / s['stored_p50']:.0f}x "
        f"({load()})"
    )


if __name__ == "__main__":
    main()
