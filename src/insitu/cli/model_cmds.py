"""``insitu encode`` (fill the feature cache), ``insitu models`` (what is available) and
``insitu segment`` (zero-shot class summary of a few frames)."""

from __future__ import annotations

import argparse
import json
import time

from insitu.cli.common import add_capture_arguments, open_from_args
from insitu.errors import ConfigError

DEFAULT_ENCODER = "bridge"


def _key_value(text: str) -> tuple[str, str]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    return key.strip(), value.strip()


def add_encoder_arguments(parser: argparse.ArgumentParser) -> None:
    """``--encoder``, ``--encoder-opt``, ``--device``, ``--cache``, ``--no-cache``."""
    g = parser.add_argument_group("encoder options")
    g.add_argument(
        "--encoder",
        default=DEFAULT_ENCODER,
        metavar="SPEC",
        help="bridge (default, offline), bridge:lite0, openclip:MODEL/PRETRAINED[@CHECKPOINT]",
    )
    g.add_argument(
        "--encoder-opt",
        type=_key_value,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="encoder option, repeatable (e.g. mode=dense, tile_px=256, top_k=10)",
    )
    g.add_argument("--device", default=None, help="cpu, cuda, cuda:1 (default: CUDA if present)")
    g.add_argument(
        "--cache",
        metavar="DIR",
        default=None,
        help="feature cache folder (default: $INSITU_CACHE, else the user cache dir)",
    )
    g.add_argument("--no-cache", action="store_true", help="neither read nor write the cache")


def encoder_from_args(args: argparse.Namespace):
    from insitu.models import default_cache_dir, load_encoder

    cache = None if args.no_cache else (args.cache or default_cache_dir())
    return load_encoder(
        args.encoder, device=args.device, cache_dir=cache, options=dict(args.encoder_opt)
    )


def add_vocabulary_arguments(parser: argparse.ArgumentParser) -> None:
    """``--vocabulary FILE`` and ``--add-classes NAMES``."""
    g = parser.add_argument_group("vocabulary")
    g.add_argument(
        "--vocabulary",
        metavar="FILE",
        help="class list, one per line, '[stuff]' marks background (default: 133 COCO-panoptic)",
    )
    g.add_argument(
        "--add-classes",
        metavar="NAMES",
        default="",
        help="comma-separated classes appended to the vocabulary",
    )


def vocabulary_from_args(args: argparse.Namespace):
    from insitu.models import Vocabulary, coco_panoptic

    vocab = Vocabulary.from_file(args.vocabulary) if args.vocabulary else coco_panoptic()
    extra = [n for n in args.add_classes.split(",") if n.strip()]
    return vocab.extend(extra) if extra else vocab


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("encode", help="encode a capture's frames into the feature cache")
    add_capture_arguments(p)
    add_encoder_arguments(p)
    p.set_defaults(func=run_encode)

    p = sub.add_parser("models", help="list encoders, whether their weights are present, and where")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=run_models)

    p = sub.add_parser("segment", help="zero-shot class shares of a capture's frames")
    add_capture_arguments(p)
    add_encoder_arguments(p)
    add_vocabulary_arguments(p)
    p.add_argument("--top", type=int, default=5, metavar="N", help="classes shown per frame")
    p.set_defaults(func=run_segment)


def run_encode(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from insitu.models import CachedEncoder

    if args.no_cache:
        raise ConfigError("insitu encode fills the cache: --no-cache makes it a no-op")
    reader = open_from_args(args)
    encoder = encoder_from_args(args)
    if not isinstance(encoder, CachedEncoder):  # encoder_from_args caches unless --no-cache
        raise ConfigError("insitu encode needs a feature cache")
    start = time.perf_counter()
    frames = 0
    for frame in tqdm(reader, total=len(reader), unit="frame", desc=f"encode {encoder.name}"):
        encoder.encode_image_dense(frame.rgb)
        frames += 1
    stats, cache = encoder.cache.stats, encoder.cache
    seconds = time.perf_counter() - start
    print(
        f"{frames} frames in {seconds:.1f} s: {stats.misses} encoded, {stats.hits} already cached\n"
        f"cache: {cache.folder} ({len(cache)} maps, {cache.size_bytes() / 1e6:.1f} MB)"
    )
    return 0


def run_models(args: argparse.Namespace) -> int:
    from insitu.models import default_cache_dir, list_encoders

    infos = list_encoders()
    if args.json:
        rows = [
            {
                "spec": i.spec,
                "description": i.description,
                "weights_present": i.weights_present,
                "locations": list(i.locations),
            }
            for i in infos
        ]
        print(json.dumps({"encoders": rows, "feature_cache": str(default_cache_dir())}, indent=2))
        return 0
    for info in infos:
        mark = "yes" if info.weights_present else "NO "
        print(f"[{mark}] {info.spec}\n      {info.description}")
        for loc in info.locations:
            print(f"      {'weights: ' if info.weights_present else 'looked in: '}{loc}")
    print(f"feature cache: {default_cache_dir()} (set $INSITU_CACHE or pass --cache to change)")
    return 0


def run_segment(args: argparse.Namespace) -> int:
    from insitu.models import ZeroShotSegmenter

    if args.top < 1:
        raise ConfigError(f"--top must be >= 1, got {args.top}")
    reader = open_from_args(args)
    encoder = encoder_from_args(args)
    segmenter = ZeroShotSegmenter(encoder, vocabulary_from_args(args))
    names = segmenter.vocabulary.names
    for frame in reader:
        probs = segmenter.segment(frame.rgb).features
        share = probs.argmax(-1).flatten().bincount(minlength=len(names)).float()
        share /= share.sum()
        top = share.topk(min(args.top, len(names)))
        classes = ", ".join(
            f"{names[int(i)]} {100 * float(v):.0f}%"
            for v, i in zip(top.values, top.indices, strict=True)
        )
        print(f"{frame.name or frame.index}: {classes}")
    return 0
