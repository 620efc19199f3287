"""Processing a capture into a new version; opening a version's scene or kept volume; the
encoders a process keeps loaded (one per spec: models take seconds to load)."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

import numpy as np

from insitu import __version__
from insitu.capture import open_capture
from insitu.capture.frame import Frame
from insitu.errors import CaptureError, NotFound
from insitu.execution import FuseBackend, LocalBackend
from insitu.execution.base import FusedCapture
from insitu.fusion import Volume, load_volume, save_volume
from insitu.memory import trim_heap
from insitu.models.cache import CachedEncoder, TextMemo
from insitu.models.registry import full_spec, weights_sha256
from insitu.models.vocabulary import Vocabulary, coco_panoptic
from insitu.pipeline import ProcessOptions, ProgressFn, describe_objects, scene_from_volume
from insitu.scene.appearance import AppearanceConfig
from insitu.scene.io import load_scene, save_scene, spill_arrays
from insitu.scene.scene import Scene, object_feature_sums
from insitu.spaces.encoders import loaded_encoder
from insitu.store import Store, Version

VOLUME_DIR = "volume"
"""Sub-folder of a version holding its fused volume, when kept."""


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
    return store_fused(
        store,
        space,
        fused,
        opts,
        vocab,
        encoder=encoder,
        view_frames=lambda: _view_frames(capture, opts),
        capture_name=Path(capture).name,
        capture_path=str(capture),
        spec=spec,
        weights=weights,
        started=t0,
        on_progress=on_progress,
        job=job,
    )


def store_fused(
    store: Store,
    space: str,
    fused: FusedCapture,
    opts: ProcessOptions,
    vocab: Vocabulary,
    *,
    encoder,
    view_frames: Callable[[], Iterable[Frame]],
    capture_name: str,
    capture_path: str,
    spec: str | None,
    weights: str | None,
    started: float,
    on_progress: ProgressFn | None = None,
    job: str | None = None,
) -> Version:
    """The second half of :func:`process_capture`, for any fused volume (an upload's, a live
    session's): scene and objects, object views from ``view_frames()``, the version stored.

    Raises:
        CaptureError: no surface was reconstructed (nothing is stored).
    """
    volume, timings = fused.volume, fused.timings
    volume.drop_scratch()  # fusion is over
    trim_heap()  # and its per-frame temporaries are freed
    scene = scene_from_volume(
        volume,
        vocab,
        encoder_name=fused.encoder_name,
        config=opts.scene,
        timings=timings,
        on_progress=on_progress,
        release_volume=not opts.keep_volume,
    )
    trim_heap()  # the scene's temporaries, before the object views load the image model
    if scene.mesh.n_faces == 0:
        raise CaptureError(
            f"capture {capture_name!r}: no surface was reconstructed (is the depth valid, "
            "and the camera's intrinsics right?); no version is stored"
        )
    created = not any(s.name == space for s in store.list_spaces())
    if created:
        store.create_space(space)
    try:
        with store.new_version(space, capture_name=capture_name) as draft:
            spill_s = 0.0
            # The objects' feature sums, kept with the version for its first search; naming
            # reads them instead of the voxel features.
            scene.object_sums = object_feature_sums(scene)
            if opts.object_views:
                # The widest arrays go to the version before the image model loads: the views
                # neither change nor read them.
                t1 = time.perf_counter()
                spill_arrays(scene, draft.path, ("cell_features", "voxel_probs"))
                spill_s = time.perf_counter() - t1
                if on_progress is not None:
                    on_progress(0.95, "views")
                t1 = time.perf_counter()
                enc = encoder or _process_encoder(opts)
                describe_objects(scene, view_frames(), enc)
                timings.extra["views_s"] = round(time.perf_counter() - t1, 3)
                trim_heap()  # the image model's activations and the views' crops
            if on_progress is not None:
                on_progress(0.98, "save")
            t1 = time.perf_counter() - spill_s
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
                    "path": capture_path,
                    "format": fused.format_name,
                    "frames_used": timings.frames,
                    "frames_skipped": fused.frames_skipped,
                    "options": dataclasses.asdict(opts.capture),
                },
                "timings": timings.to_dict()
                | {
                    "save_s": round(time.perf_counter() - t1, 3),
                    "total_s": round(time.perf_counter() - started, 3),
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
    except BaseException:
        # A space made for this version and still empty goes too: a failed processing
        # leaves nothing behind.
        if created and not store.list_versions(space):
            store.delete_space(space)
        raise
    return draft.version


def _view_frames(capture: str | Path, opts: ProcessOptions) -> Iterator[Frame]:
    """The frames object views are chosen from: an even sample of the selected frames, read
    one at a time (views keep only the colour images they need)."""
    reader = open_capture(capture, opts.capture)
    return (f for f in (reader.frame(k) for k in view_sample(len(reader))) if f is not None)


def view_sample(n: int) -> list[int]:
    """Which of ``n`` frames (positions, in capture order) object views are chosen from."""
    keep = AppearanceConfig().candidate_frames
    return sorted({int(round(i)) for i in np.linspace(0, n - 1, min(n, keep))}) if n else []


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


def _process_encoder(opts: ProcessOptions) -> TextMemo:
    # Texts kept on disk only where the options let the feature cache be (--no-cache: none).
    return TextMemo(loaded_encoder(opts.encoder, opts.device), root=opts.cache_dir)


def user_scene(store: Store, space: str, version: str | int = "latest"):
    """A version's scene as the user made it: merges, names and remembered objects applied
    from its label log (what ``insitu objects``, exports and the viewer show); returns
    (version, scene, :class:`~insitu.learn.actions.Personalization`)."""
    from insitu.learn.actions import replay_applicable

    v, scene = open_scene(store, space, version)
    scene, pers = replay_applicable(scene, store.list_labels(v.space, v.name))
    return v, scene, pers


def export_version(
    store: Store,
    space: str,
    out: str | Path,
    version: str | int = "latest",
    *,
    points: bool = False,
    features: bool = False,
) -> tuple[Version, Scene, list[Path]]:
    """Write a version for other tools into the folder ``out``: ``mesh.glb`` and ``mesh.ply``
    (gravity-aligned, with per-vertex class, object id), ``objects/`` (one GLB per object and
    ``index.json``) and, with ``points``, ``points.ply`` of the surface voxels (with their
    features when ``features``). Returns (version, scene, files written)."""
    from insitu.scene.export import export_objects, export_points, scene_mesh

    v, scene, _ = user_scene(store, space, version)
    out = Path(out)
    mesh = scene_mesh(scene)
    written = [mesh.save(out / "mesh.glb", up=scene.up), mesh.save(out / "mesh.ply", up=scene.up)]
    written.append(export_objects(scene, out / "objects"))
    if points:
        written.append(export_points(scene, out / "points.ply", features=features))
    return v, scene, written
