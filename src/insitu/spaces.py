"""Operations on spaces, shared by the CLI and the server: process a capture into a new
version, open a version's scene, search it.

They compose the library (capture, models, pipeline, scene, query) with the store; they hold
no state of their own.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from insitu import __version__
from insitu.capture import CaptureOptions, open_capture
from insitu.errors import CaptureError, ConfigError
from insitu.execution import FuseBackend, LocalBackend
from insitu.fusion import FusionConfig, save_volume
from insitu.models.registry import check_weights, full_spec, load_encoder, weights_sha256
from insitu.models.vocabulary import Vocabulary, coco_panoptic
from insitu.pipeline import ProgressFn, describe_objects, scene_from_volume
from insitu.query import QueryConfig, SceneSearch
from insitu.scene.appearance import AppearanceConfig
from insitu.scene.build import SceneConfig
from insitu.scene.io import load_scene, save_scene
from insitu.scene.scene import Scene
from insitu.store import Store, Version

DEFAULT_ENCODER = "bridge"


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
    save_volume: bool = True
    """Keep the fused volume in the version (needed to re-extract, larger on disk)."""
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
    fused = (backend or LocalBackend()).fuse(
        capture, opts, vocab, encoder=encoder, progress=progress, on_progress=on_progress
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
        t1 = time.perf_counter()
        enc = encoder or cached_encoder(opts.encoder, opts.device)
        describe_objects(scene, _view_frames(capture, opts), enc)
        timings.extra["views_s"] = round(time.perf_counter() - t1, 3)
    if not any(s.name == space for s in store.list_spaces()):
        store.create_space(space)
    with store.new_version(space, capture_name=Path(capture).name) as draft:
        t1 = time.perf_counter()
        save_scene(scene, draft.path)
        if opts.save_volume:
            save_volume(volume, draft.path / "volume")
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


@lru_cache(maxsize=4)
def cached_encoder(spec: str, device: str | None = None):
    """One loaded encoder per spec per process (models take seconds to load)."""
    return load_encoder(spec, device=device)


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
    """Search a version; returns (version, scene, QueryResult)."""
    v, scene = open_scene(store, space, version)
    enc = encoder or cached_encoder(version_encoder_spec(v, scene))
    if enc.name != scene.encoder_name:
        raise ConfigError(f"version {v.name} was made with encoder {scene.encoder_name!r}")
    return v, scene, SceneSearch(scene, enc, config)(text)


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
