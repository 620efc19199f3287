"""Encoder specs ("bridge", "bridge:lite0", "openclip:MODEL/PRETRAINED[@CKPT]") -> encoders.

Built-in prefixes are registered below; tests and plugins add their own with
:func:`register_encoder`, and installed packages can too through the ``insitu.encoders``
entry-point group (name = prefix, value = a factory).

A factory is called as ``factory(arg, device=..., options={...})`` where ``arg`` is what
follows ``prefix:`` in the spec (``""`` when absent) and ``options`` are the ``KEY=VALUE``
encoder options (strings from the command line, or typed values from code).
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

from insitu.errors import ConfigError
from insitu.models.base import Encoder, TextEncoder, WeightsNotFound

EncoderFactory = Callable[..., Encoder]
"""``factory(arg: str, *, device=None, options: dict | None = None) -> Encoder``."""
TextEncoderFactory = Callable[..., TextEncoder]
"""``factory(arg: str, *, device=None, options: dict | None = None) -> TextEncoder``: the
encoder's text side alone, when it loads faster than the whole encoder (see
:func:`load_text_encoder`)."""


@dataclass(frozen=True)
class EncoderInfo:
    """One encoder spec as ``insitu models`` lists it."""

    spec: str
    description: str
    weights_present: bool
    locations: tuple[str, ...] = ()
    """Where its weights are (or would be) looked for."""


@dataclass
class _Entry:
    factory: EncoderFactory
    describe: Callable[[], list[EncoderInfo]] | None = None
    text_factory: TextEncoderFactory | None = None


_REGISTRY: dict[str, _Entry] = {}
_ENTRY_POINT_GROUP = "insitu.encoders"


def register_encoder(
    prefix: str,
    factory: EncoderFactory,
    *,
    describe: Callable[[], list[EncoderInfo]] | None = None,
    text_factory: TextEncoderFactory | None = None,
) -> None:
    """Make ``prefix`` (and ``prefix:ARG``) loadable by :func:`load_encoder`; a later
    registration of the same prefix replaces the earlier one.

    Args:
        prefix: the spec's part before the first ``:`` (letters, digits, ``_``, ``-``).
        factory: builds the encoder, see the module docstring.
        describe: optional, lists concrete specs and whether their weights are present.
        text_factory: optional, builds the encoder's text side alone (same name, cache key
            and text embeddings) for :func:`load_text_encoder`.
    """
    if not prefix or not all(c.isalnum() or c in "_-" for c in prefix):
        raise ConfigError(f"encoder prefix must be letters, digits, '_' or '-', got {prefix!r}")
    _REGISTRY[prefix] = _Entry(factory, describe, text_factory)


def unregister_encoder(prefix: str) -> None:
    _REGISTRY.pop(prefix, None)


def _entry(prefix: str) -> _Entry:
    if prefix not in _REGISTRY:
        for ep in entry_points(group=_ENTRY_POINT_GROUP):
            if ep.name == prefix:
                _REGISTRY[prefix] = _Entry(ep.load())
                break
    if prefix not in _REGISTRY:
        raise ConfigError(
            f"unknown encoder {prefix!r}; known: {', '.join(sorted(_REGISTRY))} "
            "(e.g. bridge, bridge:lite0, openclip:ViT-B-16/laion2b_s34b_b88k)"
        )
    return _REGISTRY[prefix]


def load_encoder(
    spec: str,
    *,
    device=None,
    cache_dir: str | Path | None = None,
    options: Mapping[str, Any] | None = None,
) -> Encoder:
    """Build the encoder named by ``spec``.

    Args:
        spec: ``bridge`` (EfficientNet-Lite2 bridge), ``bridge:lite0``,
            ``openclip:MODEL/PRETRAINED``, ``openclip:MODEL@/path/to/checkpoint``, or a
            registered prefix.
        device: ``None`` / ``"auto"`` picks CUDA when present.
        cache_dir: when given, the encoder is wrapped in a
            :class:`~insitu.models.cache.CachedEncoder` storing feature maps there.
        options: encoder options (``mode``, ``tile_px``, ``temperature``, ...), see each
            backend's config dataclass.

    Raises:
        ConfigError: unknown prefix or invalid options.
        WeightsNotFound: the weights are not on this machine (the message says how to fix it).
    """
    prefix, _, arg = spec.strip().partition(":")
    encoder = _entry(prefix).factory(arg, device=device, options=dict(options or {}))
    if cache_dir is not None:
        from insitu.models.cache import CachedEncoder

        encoder = CachedEncoder(encoder, cache_dir)
    return encoder


def load_text_encoder(
    spec: str, *, device=None, options: Mapping[str, Any] | None = None
) -> TextEncoder:
    """The text side of the encoder named by ``spec``: what a search needs. Encoders that
    register a ``text_factory`` (the bridge: numpy MiniLM, no torch) load only it; the
    others load whole, as :func:`load_encoder`.

    Raises:
        ConfigError, WeightsNotFound: as :func:`load_encoder`.
    """
    prefix, _, arg = spec.strip().partition(":")
    entry = _entry(prefix)
    factory = entry.text_factory or entry.factory
    return factory(arg, device=device, options=dict(options or {}))


def has_text_side(spec: str) -> bool:
    """Whether ``spec``'s encoder registers a text side of its own (what
    :func:`load_text_encoder` then loads instead of the whole encoder); False for an
    unknown encoder."""
    try:
        return _entry(spec.strip().partition(":")[0]).text_factory is not None
    except ConfigError:
        return False


def list_encoders() -> list[EncoderInfo]:
    """Every registered encoder that can describe itself, with its weights' status."""
    out: list[EncoderInfo] = []
    for prefix in sorted(_REGISTRY):
        describe = _REGISTRY[prefix].describe
        if describe is None:
            out.append(EncoderInfo(prefix, "(registered at run time)", True))
            continue
        try:
            out.extend(describe())
        except Exception as exc:  # a broken backend must not hide the others
            out.append(EncoderInfo(prefix, f"unavailable: {exc}", False))
    return out


def full_spec(spec: str) -> str:
    """``spec`` with a checkpoint path made absolute (``openclip:M@ckpt.pt`` ->
    ``openclip:M@/abs/ckpt.pt``), so that it loads the same weights from anywhere later."""
    prefix, _, arg = spec.strip().partition(":")
    if prefix != "openclip" or "@" not in arg:
        return spec.strip()
    head, _, ckpt = arg.partition("@")
    return f"openclip:{head}@{Path(ckpt).expanduser().resolve()}"


def weights_file(spec: str) -> Path | None:
    """The one weights file a spec loads, when it has one (OpenCLIP); ``None`` for encoders
    whose weights come with installed packages (the bridge) or from a registered factory.

    Raises:
        WeightsNotFound: the spec names a file that is not there.
    """
    prefix, _, arg = spec.strip().partition(":")
    if prefix != "openclip":
        return None
    from insitu.models.openclip import OpenClipSpec, resolve_checkpoint

    return Path(resolve_checkpoint(OpenClipSpec.parse(arg)))


_HASHES: dict[tuple[str, int, int], str] = {}


def weights_sha256(spec: str) -> str | None:
    """SHA-256 of the weights file ``spec`` loads (cached per file, size and mtime), or
    ``None`` when it has none (see :func:`weights_file`)."""
    import hashlib

    path = weights_file(spec)
    if path is None:
        return None
    st = path.stat()
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    if key not in _HASHES:
        digest = hashlib.sha256()
        with open(path, "rb") as f:
            while chunk := f.read(1 << 22):
                digest.update(chunk)
        _HASHES[key] = digest.hexdigest()
    return _HASHES[key]


def check_weights(spec: str, expected_sha256: str | None, *, what: str) -> None:
    """Raise :class:`ConfigError` when ``spec``'s weights file is not the one ``what`` (a
    version) was made with: its features would be in another embedding space."""
    if expected_sha256 is None:
        return
    found = weights_sha256(spec)
    if found is not None and found != expected_sha256:
        name = weights_file(spec).name  # type: ignore[union-attr]
        raise ConfigError(
            f"{what} was made with the weights {name} of SHA-256 {expected_sha256[:12]}..., "
            f"but that file now has SHA-256 {found[:12]}...: a different model, whose "
            "features would not match; restore the checkpoint or re-process the capture"
        )


def config_from_options(cls: type, options: Mapping[str, Any], *, where: str):
    """Build config dataclass ``cls`` from options whose values may be strings.

    Tuples of ints are written ``1024x768`` or ``1024,768``; booleans ``true``/``false``.
    """
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in options.items():
        key = key.replace("-", "_")
        if key not in names:
            raise ConfigError(f"{where}: unknown option {key!r}; valid: {', '.join(sorted(names))}")
        kwargs[key] = _convert(value, hints[key], f"{where}: option {key}")
    return cls(**kwargs)


def _convert(value: Any, hint: Any, where: str) -> Any:
    if not isinstance(value, str):
        return tuple(value) if typing.get_origin(hint) is tuple else value
    try:
        if hint is bool:
            if value.lower() not in ("1", "0", "true", "false", "yes", "no"):
                raise ValueError(value)
            return value.lower() in ("1", "true", "yes")
        if hint in (int, float, str):
            return hint(value)
        if typing.get_origin(hint) is tuple:
            parts = value.replace("x", ",").split(",")
            return tuple(t(p) for t, p in zip(typing.get_args(hint), parts, strict=True))
    except ValueError:
        raise ConfigError(f"{where}: cannot read {value!r} as {hint}") from None
    return value


# --- built-in backends --------------------------------------------------------------------


def _bridge_config(arg: str, options: dict | None):
    from insitu.models.bridge_text import BridgeConfig

    opts = dict(options or {})
    if arg:
        opts["variant"] = arg
    return config_from_options(BridgeConfig, opts, where="bridge")


def _bridge_factory(arg: str, *, device=None, options: dict | None = None) -> Encoder:
    from insitu.models.bridge import BridgeEncoder

    return BridgeEncoder(_bridge_config(arg, options), device=device)


def _bridge_text_factory(arg: str, *, device=None, options: dict | None = None) -> TextEncoder:
    from insitu.models.bridge_text import BridgeText

    return BridgeText(_bridge_config(arg, options))


def _bridge_describe() -> list[EncoderInfo]:
    from insitu.models.bridge_text import efficientnet_weights_path
    from insitu.models.text_minilm import minilm_dir

    out = []
    for variant, spec in (("lite2", "bridge"), ("lite0", "bridge:lite0")):
        places, ok = [], True
        for find in (lambda v=variant: efficientnet_weights_path(v), lambda: minilm_dir()):
            try:
                places.append(str(find()))
            except WeightsNotFound as exc:
                ok = False
                places.append(str(exc))
        out.append(
            EncoderInfo(
                spec,
                f"EfficientNet-{variant.capitalize()} ImageNet classes bridged into "
                "all-MiniLM-L6-v2 text space (384-d, offline default)",
                ok,
                tuple(places),
            )
        )
    return out


def _openclip_factory(arg: str, *, device=None, options: dict | None = None) -> Encoder:
    from insitu.models.openclip import OpenClipConfig, load_openclip

    config = config_from_options(OpenClipConfig, options or {}, where="openclip")
    return load_openclip(arg, config=config, device=device)


SUGGESTED_OPENCLIP = (
    ("ViT-B-16", "laion2b_s34b_b88k"),
    ("ViT-B-32", "laion2b_s34b_b79k"),
    ("ViT-B-32-quickgelu", "laion400m_e32"),  # the paper's reference model
)


def _openclip_describe() -> list[EncoderInfo]:
    import open_clip

    from insitu.models.openclip import find_weights

    out = []
    for model, tag in open_clip.list_pretrained():
        path, looked = find_weights(model, tag)
        if path is not None or (model, tag) in SUGGESTED_OPENCLIP:
            out.append(
                EncoderInfo(
                    f"openclip:{model}/{tag}",
                    "OpenCLIP " + ("(weights cached)" if path else "(not downloaded)"),
                    path is not None,
                    (path,) if path else tuple(looked),
                )
            )
    out.append(
        EncoderInfo(
            "openclip:MODEL@/path/to/checkpoint",
            "any open_clip architecture with a local checkpoint file",
            True,
        )
    )
    return out


register_encoder(
    "bridge", _bridge_factory, describe=_bridge_describe, text_factory=_bridge_text_factory
)
register_encoder("openclip", _openclip_factory, describe=_openclip_describe)

__all__ = [
    "EncoderFactory",
    "EncoderInfo",
    "config_from_options",
    "has_text_side",
    "list_encoders",
    "load_encoder",
    "register_encoder",
    "unregister_encoder",
]
