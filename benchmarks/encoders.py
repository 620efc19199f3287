"""Encoder cost: milliseconds per frame for each backend and mode, and tiled / dense ratios.

Every backend encodes the same real RedKitchen frame at 640x480 and resized to 1024x768.
Modes:
- ``tiled``: the paper's tiles (image resized to 1024x768, 256 px tiles at stride 128: 35
  tiles, each encoded at the model's input size), so the input size barely matters;
- ``dense``: one pass with the default long side (448 px for both backends);
- ``dense-native``: one pass at the frame's own resolution (long side 640 or 1024).
Runs are interleaved round-robin (machine noise hits every variant alike); the minimum (the
least disturbed by other load) and the median of the repeats are reported, after one warm-up
call each. The tiled / dense ratios compare the same backend in the same run.

OpenCLIP weights cannot be downloaded here, so its rows use a randomly initialised ViT-B-16:
the same architecture, hence the same compute, as the real model.

``--zero-shot`` instead measures the bridge's retrieval quality: skimage photos (does each
photo's mean feature pick its own caption among the others?) and hand-drawn object boxes on
RedKitchen frames (per query: AUC = chance that a cell inside the object's box scores above a
cell outside, 0.5 = chance; pointing = the best-scoring cell lies in a box).

Usage: ``python benchmarks/encoders.py [--repeats 3] [--threads N] [--skip-openclip]``
or ``python benchmarks/encoders.py --zero-shot``
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "7scenes-redkitchen"
SIZES = {"640x480": (480, 640), "1024x768": (768, 1024)}


def load_frame(hw: tuple[int, int]) -> np.ndarray:
    from PIL import Image

    path = DATA / "frame-000000.color.jpg"
    if path.is_file():
        img = Image.open(path).convert("RGB")
    else:  # no shared data: a synthetic frame costs the same
        img = Image.fromarray(np.random.default_rng(0).integers(0, 256, (480, 640, 3), np.uint8))
    return np.asarray(img.resize((hw[1], hw[0]), Image.BILINEAR))


def build_encoders(skip_openclip: bool) -> dict[str, object]:
    import dataclasses

    from insitu.models import load_encoder

    encs: dict[str, object] = {}
    for spec in ("bridge:lite0", "bridge"):
        base = load_encoder(spec, device="cpu")
        for mode in ("tiled", "dense", "dense-native"):
            e = object.__new__(type(base))
            e.__dict__.update(base.__dict__)  # share the networks; only the config differs
            e.config = dataclasses.replace(
                base.config, mode="tiled" if mode == "tiled" else "dense"
            )
            encs[f"{spec} {mode}"] = e
    if not skip_openclip:
        import open_clip

        from insitu.models.openclip import OpenClipConfig, OpenClipEncoder

        model = open_clip.create_model("ViT-B-16")  # random init: no weights download
        tok = open_clip.get_tokenizer("ViT-B-16")
        for mode in ("tiled", "dense", "dense-native"):
            cfg = OpenClipConfig(mode="tiled" if mode == "tiled" else "dense")
            encs[f"openclip:ViT-B-16(random) {mode}"] = OpenClipEncoder(
                model, tok, name="openclip:ViT-B-16/random", config=cfg, device="cpu"
            )
    return encs


def configure(enc, label: str, hw: tuple[int, int]) -> None:
    import dataclasses

    if label.endswith("dense-native"):
        enc.config = dataclasses.replace(enc.config, dense_long_side=max(hw))
    elif label.endswith(" dense"):
        enc.config = dataclasses.replace(enc.config, dense_long_side=448)


# Boxes (x0, y0, x1, y1) in 640x480 pixels, drawn by looking at the frames.
KITCHEN_BOXES = {
    0: {"a chair": [(175, 130, 300, 360), (330, 360, 620, 480)], "a dining table": [(225, 160, 640, 400)],
        "a cup of coffee": [(355, 155, 405, 205)], "a magazine": [(495, 255, 600, 340), (400, 190, 495, 240)]},
    100: {"a chair": [(400, 155, 590, 480)], "a kitchen cabinet": [(60, 80, 640, 350)]},
    300: {"a television": [(445, 0, 610, 25)], "a cup of coffee": [(58, 210, 105, 260), (480, 285, 525, 338)],
          "a magazine": [(180, 305, 320, 410), (30, 240, 235, 335)], "a dining table": [(0, 210, 640, 480)],
          "a chair": [(160, 180, 310, 240), (500, 200, 640, 270)]},
    400: {"a chair": [(510, 190, 640, 400), (240, 95, 370, 170)], "a dining table": [(0, 110, 600, 480)],
          "a cup of coffee": [(80, 150, 125, 205)], "a game controller": [(265, 250, 372, 332)],
          "a plastic box": [(145, 160, 320, 275)]},
    450: {"a television": [(330, 0, 420, 100), (480, 20, 640, 170)], "a cup of coffee": [(75, 350, 125, 405)],
          "a dining table": [(0, 260, 480, 480)], "a chair": [(245, 265, 370, 365)]},
    650: {"a chair": [(240, 240, 460, 480)], "a cup of coffee": [(562, 310, 640, 385)],
          "a dining table": [(440, 280, 640, 480)], "a kitchen cabinet": [(80, 110, 640, 300)],
          "a sink": [(320, 75, 560, 110)]},
    850: {"a television": [(100, 0, 370, 40)], "a chair": [(320, 205, 445, 300), (0, 290, 175, 470)],
          "a dining table": [(150, 205, 640, 480)], "a cup of coffee": [(448, 310, 497, 358)],
          "a plastic box": [(475, 245, 615, 340)]},
}  # fmt: skip
PHOTOS = {"a cat": "chelsea", "a cup of coffee": "coffee", "a rocket": "rocket",
          "an astronaut": "astronaut", "a motorcycle": "stereo_motorcycle"}  # fmt: skip


def zero_shot() -> None:
    import dataclasses

    import skimage.data
    import torch
    import torch.nn.functional as F
    from PIL import Image

    from insitu.models import load_encoder

    photos = {}
    for text, fn in PHOTOS.items():
        img = getattr(skimage.data, fn)()
        photos[text] = img[0] if isinstance(img, tuple) else img
    frames = {
        i: np.asarray(Image.open(DATA / f"frame-{i:06d}.color.jpg").convert("RGB"))
        for i in KITCHEN_BOXES
    }
    queries = sorted({q for boxes in KITCHEN_BOXES.values() for q in boxes})
    for spec in ("bridge:lite0", "bridge"):
        base = load_encoder(spec, device="cpu")
        for mode in ("dense", "tiled"):
            enc = object.__new__(type(base))
            enc.__dict__.update(base.__dict__)
            enc.config = dataclasses.replace(base.config, mode=mode)
            # photos: rank of the right caption for each photo's mean feature
            texts = enc.encode_text(list(PHOTOS))
            ranks = []
            for j, img in enumerate(photos.values()):
                f = enc.encode_image_dense(img).features
                s = texts @ F.normalize(f.reshape(-1, enc.dim).mean(0), dim=0)
                ranks.append(int((s > s[j]).sum()))
            # kitchen: per-query AUC and pointing over the annotated boxes
            qe = dict(zip(queries, enc.encode_text(queries), strict=True))
            auc: dict[str, list[float]] = {}
            point: dict[str, list[int]] = {}
            for i, boxes in KITCHEN_BOXES.items():
                fm = enc.encode_image_dense(frames[i])
                X, Y = torch.meshgrid(fm.x, fm.y, indexing="xy")
                for q, bs in boxes.items():
                    s = fm.features @ qe[q]
                    inside = torch.zeros_like(s, dtype=torch.bool)
                    for x0, y0, x1, y1 in bs:
                        inside |= (X >= x0) & (X <= x1) & (Y >= y0) & (Y <= y1)
                    if not inside.any():  # box smaller than a cell: the cell nearest its centre
                        cx, cy = (bs[0][0] + bs[0][2]) / 2, (bs[0][1] + bs[0][3]) / 2
                        d = (X - cx) ** 2 + (Y - cy) ** 2
                        inside = d == d.min()
                    point.setdefault(q, []).append(int(inside.flatten()[s.argmax()]))
                    auc.setdefault(q, []).append(
                        float((s[inside][:, None] > s[~inside][None]).float().mean())
                    )
            mean_auc = statistics.mean(v for vs in auc.values() for v in vs)
            print(f"\n{spec} {mode} (cells {tuple(fm.features.shape[:2])} on 640x480)")
            print(
                f"  photos: caption rank per photo {dict(zip(PHOTOS.values(), ranks, strict=True))} "
                f"(0 = its own caption is the best of {len(PHOTOS)})"
            )
            hits = sum(sum(v) for v in point.values())
            total = sum(len(v) for v in point.values())
            print(f"  kitchen: mean AUC {mean_auc:.2f}, pointing {hits}/{total}")
            print(
                "  per query, AUC (pointing): "
                + ", ".join(
                    f"{q} {statistics.mean(auc[q]):.2f} ({sum(point[q])}/{len(point[q])})"
                    for q in sorted(auc)
                )
            )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument("--skip-openclip", action="store_true")
    ap.add_argument("--zero-shot", action="store_true", help="measure retrieval quality instead")
    args = ap.parse_args()

    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, CPU, torch.get_num_threads() = {torch.get_num_threads()}")
    if args.zero_shot:
        zero_shot()
        return
    if not args.skip_openclip:
        print("OpenCLIP rows: randomly initialised ViT-B-16 (same compute as the real weights)")
    encs = build_encoders(args.skip_openclip)
    frames = {name: load_frame(hw) for name, hw in SIZES.items()}
    times: dict[tuple[str, str], list[float]] = {}
    cells: dict[tuple[str, str], str] = {}
    with torch.inference_mode():
        for size, rgb in frames.items():  # warm-up, and the grid each variant produces
            for label, enc in encs.items():
                configure(enc, label, rgb.shape[:2])
                fm = enc.encode_image_dense(rgb)
                cells[label, size] = f"{fm.features.shape[0]}x{fm.features.shape[1]}"
        for _ in range(args.repeats):
            for size, rgb in frames.items():
                for label, enc in encs.items():
                    configure(enc, label, rgb.shape[:2])
                    t0 = time.perf_counter()
                    enc.encode_image_dense(rgb)
                    times.setdefault((label, size), []).append(time.perf_counter() - t0)
        text_ms = {}
        prompts = [f"a photo of a {i}" for i in range(133)]
        for label, enc in encs.items():
            backend = label.rsplit(" ", 1)[0]
            if backend not in text_ms:
                enc.encode_text(prompts[:8])  # warm-up
                t0 = time.perf_counter()
                enc.encode_text(prompts)
                text_ms[backend] = (time.perf_counter() - t0) * 1000

    print(
        f"\n{'backend':32} {'mode':13} {'frame':9} {'cells':7} {'min ms':>9} {'median ms':>10}"
        f"  ({args.repeats} runs; the min is the least disturbed by other load)"
    )
    med = {k: statistics.median(v) * 1000 for k, v in times.items()}
    best = {k: min(v) * 1000 for k, v in times.items()}
    for (label, size), ms in med.items():
        backend, mode = label.rsplit(" ", 1)
        print(
            f"{backend:32} {mode:13} {size:9} {cells[label, size]:7} {best[label, size]:9.1f} {ms:10.1f}"
        )
    print("\ntiled / dense ratios of the min times (same backend, same run):")
    for label in encs:
        if not label.endswith(" tiled"):
            continue
        backend = label[: -len(" tiled")]
        for size in SIZES:
            t = best[label, size]
            d = best[f"{backend} dense", size]
            n = best[f"{backend} dense-native", size]
            print(
                f"  {backend:32} {size:9} tiled/dense = {t / d:5.1f}   "
                f"tiled/dense-native = {t / n:5.1f}"
            )
    print("\nencode_text, 133 prompts (the COCO-panoptic vocabulary size):")
    for backend, ms in text_ms.items():
        print(f"  {backend:32} {ms:8.1f} ms")


if __name__ == "__main__":
    main()
