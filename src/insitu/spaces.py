"""Operations on spaces, shared by the CLI and the server: process a capture into a new
version, open a version's scene or its kept volume, search it.

They compose the library (capture, models, pipeline, scene, query) with the store. The only
state they keep is derived and safe to lose: one loaded encoder per spec and the searchers of
a few recently searched versions (versions never change once written).
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from insitu import __version__
from insitu.capture import CaptureOptions, open_capture
from insitu.defaults import DEFAULT_ENCODER
from insitu.errors import CaptureError, ConfigError, NotFound
from insitu.execution import FuseBackend, LocalBackend
from insitu.fusion import FusionConfig, Volume, load_volume, save_volume
from insitu.models.cache import CachedEncoder, TextMemo, default_cache_dir, weights_fingerprint
from insitu.models.registry import check_weights, full_spec, load_encoder, weights_sha256
from insitu.models.vocabulary import Vocabulary, coco_panoptic
from insitu.pipeline import ProgressFn, describe_objects, scene_from_volume
from insitu.query import QueryConfig, SceneSearch
from insitu.scene.appearance import AppearanceConfig
from insitu.scene.build import SceneConfig
from insitu.scene.io import load_scene, save_scene
from insitu.scene.scene import Scene
from insitu.store import Store, Version

VOLUME_DIR = "volume"
"""Sub-folder of a version holding its fused volume, when kept."""


@dataclass(frozen=True)
class ProcessOptions:
    """Everything that decides how a capture becomes a version."""

    encoder: str = DEFAULT_ENCODER
    """Encoder spec (``bridge``, ``bridge:lite0``, ``openclip:MODEL/PRETRAINED``)."""
    capture: CaptureOptions = field(default_factory=CaptureOptions)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)
    vocabulary_file: str | None = None
    """Class list file (default: the 133 COCO-panoptic classes)."""
    device: str | None = None
    cache_dir: str | None = None
    """Feature-map cache (re-processing a capture then costs no re-encoding)."""
    keep_volume: bool = False
    """Also store the fused volume (compressed) in the version: needed only to re-extract or
    extend it later (:func:`open_volume`); search, objects, labels, learning and diff work on
    the scene alone. About twice the size of the scene (RedKitchen, 4 cm)."""
    object_views: bool = True
    """Encode each object's best object-centred views into its feature and name
    (:mod:`insitu.scene.appearance`; re-reads a sample of the capture's frames)."""


def load_vocabulary(path: str | None) -> Vocabulary:
    return coco_panoptic() if path is None else Vocabulary.from_file(path)


def process_capture(
    store: Store,
    space: str,
    capture: str | Path,
    options: ProcessOptions | None = None,
    *,
    encoder=None,
    backend: FuseBackend | None = None,
    progress: bool = True,
    on_progress: ProgressFn | None = None,
    job: str | None = None,
) -> Version:
    """Process ``capture`` into the next version of ``space`` (created if missing).

    Args:
        encoder: an already built encoder instead of ``options.encoder`` (tests, servers
            that keep one loaded; local backend only).
        backend: where fusion runs (default :class:`~insitu.execution.LocalBackend`; a
            :class:`~insitu.execution.ray_backend.RayBackend` shards it over a cluster).
            Post-processing runs here, once, on the fused volume.
        on_progress: ``on_progress(fraction, stage)`` at each stage: ``encoder`` (loading
            it), ``fuse`` (each frame: encoded and fused), ``scene`` (mesh and objects),
            ``done`` (the scene is built), ``views`` (object views encoded), ``save``.
        job: the id of the store job doing this; the manifest names it, so that recovery
            can finish the job's record when a crash came after the version was written.
    """
    opts = options or ProcessOptions()
    t0 = time.perf_counter()
    # The full spec and the weights' hash let search reload exactly this encoder later
    # (hashed first: a missing checkpoint fails before any work). A given encoder may not
    # come from opts.encoder (tests): then only its embedding space's name is kept.
    spec: str | None = full_spec(opts.encoder)
    if encoder is not None and spec.partition(":")[0] != encoder.name.partition(":")[0]:
        spec = None
    weights = weights_sha256(spec) if spec is not None else None
    vocab = load_vocabulary(opts.vocabulary_file)
    backend = backend or LocalBackend()
    fuse_encoder = encoder
    if isinstance(backend, LocalBackend):
        # One model per process for fusion and the object views (loading takes seconds),
        # reading and writing the feature cache when the options name one.
        if encoder is None and on_progress is not None:
            on_progress(0.0, "encoder")
        encoder = encoder or _process_encoder(opts)
        fuse_encoder = encoder
        if opts.cache_dir and not isinstance(encoder, CachedEncoder):
            fuse_encoder = CachedEncoder(encoder, opts.cache_dir)
    if on_progress is not None:
        on_progress(0.0, "fuse")
    fused = backend.fuse(
        capture, opts, vocab, encoder=fuse_encoder, progress=progress, on_progress=on_progress
    )
    volume, timings = fused.volume, fused.timings
    scene = scene_from_volume(
        volume,
        vocab,
        encoder_name=fused.encoder_name,
        config=opts.scene,
        timings=timings,
        on_progress=on_progress,
    )
    if scene.mesh.n_faces == 0:
        raise CaptureError(
            f"capture {Path(capture).name!r}: no surface was reconstructed (is the depth valid, "
            "and the camera's intrinsics right?); no version is stored"
        )
    if opts.object_views:
        if on_progress is not None:
            on_progress(0.95, "views")
        t1 = time.perf_counter()
        enc = encoder or _process_encoder(opts)
        describe_objects(scene, _view_frames(capture, opts), enc)
        timings.extra["views_s"] = round(time.perf_counter() - t1, 3)
    if not any(s.name == space for s in store.list_spaces()):
        store.create_space(space)
    if on_progress is not None:
        on_progress(0.98, "save")
    with store.new_version(space, capture_name=Path(capture).name) as draft:
        t1 = time.perf_counter()
        save_scene(scene, draft.path)
        if opts.keep_volume:
            save_volume(volume, draft.path / VOLUME_DIR, compact=True)
        draft.manifest = {
            "encoder": fused.encoder_name,
            "encoder_spec": spec or fused.encoder_name,
            "encoder_weights_sha256": weights,
            "feature_dim": fused.feature_dim,
            "vocabulary": list(vocab.names),
            "voxel_size_m": opts.fusion.voxel_size_m,
            "fusion": opts.fusion.to_dict(),
            "capture": {
                "path": str(capture),
                "format": fused.format_name,
                "frames_used": timings.frames,
                "frames_skipped": fused.frames_skipped,
                "options": dataclasses.asdict(opts.capture),
            },
            "timings": timings.to_dict()
            | {
                "save_s": round(time.perf_counter() - t1, 3),
                "total_s": round(time.perf_counter() - t0, 3),
            },
            "counts": {
                "surface_voxels": len(scene.voxel_coords),
                "vertices": scene.mesh.n_vertices,
                "faces": scene.mesh.n_faces,
                "objects": len(scene.objects),
            },
            "software": f"insitu {__version__}",
            "volume_kept": opts.keep_volume,
        }
        if job is not None:
            draft.manifest["job"] = job
    return draft.version


def _view_frames(capture: str | Path, opts: ProcessOptions) -> list:
    """The frames object views are chosen from: an even sample of the selected frames."""
    reader = open_capture(capture, opts.capture)
    n = len(reader)
    keep = AppearanceConfig().candidate_frames
    picks = sorted({int(round(i)) for i in np.linspace(0, n - 1, min(n, keep))}) if n else []
    return [f for f in (reader.frame(k) for k in picks) if f is not None]


def open_scene(store: Store, space: str, version: str | int = "latest") -> tuple[Version, Scene]:
    """A version's scene (arrays memory-mapped)."""
    v = store.get_version(space, version)
    return v, load_scene(v.path)


def open_volume(
    store: Store, space: str, version: str | int = "latest", *, device=None
) -> tuple[Version, Volume]:
    """A version's fused volume, to re-extract its mesh and scene or to fuse more frames in.

    Raises:
        NotFound: the version was processed without ``keep_volume`` (the default).
    """
    v = store.get_version(space, version)
    folder = v.path / VOLUME_DIR
    if not (folder / "volume.json").is_file():
        raise NotFound(
            f"{space}/{v.name} has no fused volume: it was processed without --keep-volume. "
            "Search, objects, labels, learning and diff work without it; re-extracting or "
            "extending the version needs it (process the capture again with --keep-volume)"
        )
    return v, load_volume(folder, device=device)


@lru_cache(maxsize=4)
def loaded_encoder(spec: str, device: str | None = None):
    """One loaded encoder per spec per process (models take seconds to load)."""
    return load_encoder(spec, device=device)


@lru_cache(maxsize=4)
def cached_encoder(spec: str, device: str | None = None):
    """The searching encoder: :func:`loaded_encoder` remembering its text embeddings, in
    memory and in the user cache folder: every search of every version shares the class-name
    negatives, and a new process embeds only texts never seen before."""
    return TextMemo(loaded_encoder(spec, device), root=default_cache_dir())


def _process_encoder(opts: ProcessOptions) -> TextMemo:
    # Texts kept on disk only where the options let the feature cache be (--no-cache: none).
    return TextMemo(loaded_encoder(opts.encoder, opts.device), root=opts.cache_dir)


def version_encoder_spec(v: Version, scene: Scene) -> str:
    """The spec that loads the encoder a version was made with: the full spec stored in its
    manifest (a checkpoint's whole path), else (older versions) the embedding space's name.

    Raises:
        ConfigError: the checkpoint file has changed since (another SHA-256).
    """
    spec = v.manifest.get("encoder_spec") or scene.encoder_name
    check_weights(spec, v.manifest.get("encoder_weights_sha256"), what=f"version {v.name}")
    return spec


def search(
    store: Store,
    space: str,
    text: str,
    *,
    version: str | int = "latest",
    encoder=None,
    config: QueryConfig | None = None,
):
    """Search a version; returns (version, scene, QueryResult).

    The version's searcher (its scene, fp32 features and embedded class-name negatives) is
    kept for the next call, as the server keeps it: a new text then costs its own embedding
    and one scoring pass, not a scene load and 133 negative embeddings.
    """
    v = store.get_version(space, version)
    key = (str(v.path), v.created.isoformat(), id(encoder), config)
    with _SEARCHERS_LOCK:
        searcher, weights = _SEARCHERS.get(key, (None, None))
    # Weights replaced on disk since (a stat, not a hash): open afresh, which checks them.
    if searcher is not None and _weights_stamp(searcher.encoder) != weights:
        searcher = None
    if searcher is None:
        scene = load_scene(v.path)
        enc = encoder or cached_encoder(version_encoder_spec(v, scene))
        if enc.name != scene.encoder_name:
            raise ConfigError(f"version {v.name} was made with encoder {scene.encoder_name!r}")
        searcher = SceneSearch(scene, enc, config)
        weights = _weights_stamp(enc)
    with _SEARCHERS_LOCK:
        _SEARCHERS[key] = (searcher, weights)
        _SEARCHERS.move_to_end(key)
        while len(_SEARCHERS) > _SEARCHERS_KEPT:
            _SEARCHERS.popitem(last=False)
    return v, searcher.scene, searcher(text)


def _weights_stamp(encoder) -> str | None:
    files = tuple(getattr(encoder, "weights_files", ()))
    try:
        return weights_fingerprint(files) if files else None
    except OSError:  # a weight file is gone: never equal, so the version is opened (checked)
        return "missing"


_SEARCHERS: OrderedDict[tuple, tuple[SceneSearch, str | None]] = OrderedDict()
"""Recently searched versions (versions never change; the key has the creation time, so a
deleted and re-made version is a new entry). ``id(encoder)``: a caller's own encoder object
is kept alive by its searcher, so its id is not reused while the entry lives. Each searcher
is kept with the stamp of its encoder's weight files."""
_SEARCHERS_KEPT = 4
_SEARCHERS_LOCK = threading.Lock()


def carry_over(store: Store, space: str, base: str, version: str, diff) -> list:
    """Log on ``version`` what the user taught on ``base`` for every remembered object the
    ``diff`` (of ``version`` against ``base``) found: fragments merged, the object
    remembered under its label, its personal name
    (:meth:`insitu.learn.diff.Diff.carry_forward`). Objects the user already taught on
    ``version`` keep what the user did; running it again adds nothing. Returns the labels
    added."""
    from insitu.learn.actions import replay_applicable

    _, new_scene = open_scene(store, space, version)
    _, taught = replay_applicable(new_scene, store.list_labels(space, version))
    added = []
    for action in diff.carry_forward(taught, base=base):
        payload = {k: v for k, v in action.items() if k != "action"}
        added.append(store.add_label(space, version, action["action"], payload))
    return added


def model_folder(store: Store, space: str) -> Path:
    """Where a space's in-situ model lives (``<space folder>/.model``; the server's too)."""
    from insitu.learn.persist import MODEL_DIR

    return store.get_space(space).path / MODEL_DIR


def learn_space(
    store: Store,
    space: str,
    versions: list[str] | None = None,
    *,
    fresh: bool = False,
    config=None,
):
    """Train (or fine-tune) the space's in-situ model on what the user taught on
    ``versions`` (default: all) and install it (atomically); returns the
    :class:`~insitu.learn.train.TrainResult`. A model of another encoder is not fine-tuned
    but replaced.

    Raises:
        Conflict: nothing is remembered on those versions.
    """
    from insitu.errors import Conflict
    from insitu.learn.persist import install_model, load_model
    from insitu.learn.train import TrainConfig, train_model, training_sources

    names = versions or [v.name for v in store.list_versions(space)]

    def logs():
        for name in names:
            v, scene = open_scene(store, space, name)
            yield v.name, scene, store.list_labels(space, v.name)

    sources = training_sources(logs())
    if not sources:
        raise Conflict(f"nothing to learn in {space!r}: remember objects first (insitu label)")
    cfg = config or TrainConfig()
    folder = model_folder(store, space)
    init = None
    if not fresh and (folder / "labels.json").is_file():
        init = load_model(folder, device=cfg.device)
        try:
            for src in sources:
                init.check_scene(src.scene)
        except ConfigError:
            init = None  # another encoder now: start afresh
    result = train_model(sources, init=init, config=cfg)
    result.model.meta = {
        **result.model.meta,
        "space": space,
        "trained_at": time.strftime("%Y-%m-%dT%H:%M:%S+00:00", time.gmtime()),
        "fine_tuned": init is not None,
    }
    install_model(result.model, folder)
    return result


def diff_space(store: Store, space: str, base: str, version: str, *, device: str | None = None):
    """The diff of ``version`` against ``base`` with the space's model, each scene with its
    own version's merges applied; returns ``(diff, old scene, new scene)``.

    Raises:
        NotFound: no model yet, or an unknown version.
    """
    from insitu.errors import NotFound
    from insitu.learn.actions import replay_applicable
    from insitu.learn.diff import diff_versions
    from insitu.learn.persist import load_model

    folder = model_folder(store, space)
    if not (folder / "labels.json").is_file():
        raise NotFound(f"space {space!r} has no in-situ model: run `insitu learn` first")
    model = load_model(folder, device=device)
    b, old_scene = open_scene(store, space, base)
    v, new_scene = open_scene(store, space, version)
    old, pers = replay_applicable(old_scene, store.list_labels(space, b.name))
    new, _ = replay_applicable(new_scene, store.list_labels(space, v.name))
    return diff_versions(old, new, model, pers), old, new
