"""The processing pipeline: capture -> encoder + segmenter -> multichannel fusion -> scene.

The CLI and the server call this; it only composes the stages.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

from insitu.capture.base import CaptureOptions
from insitu.capture.frame import Frame
from insitu.defaults import DEFAULT_ENCODER
from insitu.fusion import COLOR, ChannelSpec, FusionConfig, Volume
from insitu.fusion.pipeline import Timings, fuse_frames
from insitu.models.base import Encoder
from insitu.models.segment import PROMPT_TEMPLATE, Segmenter
from insitu.models.vocabulary import Vocabulary
from insitu.scene.appearance import AppearanceConfig, add_object_features
from insitu.scene.build import SceneConfig, build_scene
from insitu.scene.scene import FEATURE, SEMANTIC, Scene

ProgressFn = Callable[[float, str], None]
"""``progress(fraction in [0, 1], stage name)``."""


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
    extend it later (:func:`insitu.spaces.open_volume`); search, objects, labels, learning and diff work on
    the scene alone. About twice the size of the scene (RedKitchen, 4 cm)."""
    object_views: bool = True
    """Encode each object's best object-centred views into its feature and name
    (:mod:`insitu.scene.appearance`; re-reads a sample of the capture's frames)."""


def semantic_volume(
    config: FusionConfig, encoder: Encoder, segmenter: Segmenter, *, device=None
) -> Volume:
    """An empty volume with colour, feature (D) and class-probability (C) channels."""
    channels = (
        COLOR,
        ChannelSpec(FEATURE, encoder.dim, pooled=True),
        ChannelSpec(SEMANTIC, len(segmenter.vocabulary), pooled=True),
    )
    return Volume(config, channels=channels, device=device)


def fuse_semantic(
    frames: Iterable[Frame],
    volume: Volume,
    encoder: Encoder,
    segmenter: Segmenter,
    *,
    total: int | None = None,
    progress: bool = True,
    on_progress: ProgressFn | None = None,
    timings: Timings | None = None,
) -> Timings:
    """Encode each frame and integrate geometry, colour, features and class probabilities."""
    # The segmenter's class names are embedded: an encoder whose text model can step aside
    # (the bridge's memory-mapped MiniLM) hands its pages back for the fusion.
    release = getattr(encoder, "release_text_weights", None)
    if callable(release):
        release()

    def maps(frame: Frame) -> dict:
        fmap = encoder.encode_image_dense(frame.rgb)
        return {FEATURE: fmap, SEMANTIC: segmenter.segment(frame.rgb, fmap)}

    def on_frame(i: int, _frame: Frame) -> None:
        if on_progress is not None and total:
            on_progress(0.9 * (i + 1) / total, "fuse")

    _, t = fuse_frames(
        frames,
        volume=volume,
        maps=maps,
        total=total,
        progress=progress,
        on_frame=on_frame,
        timings=timings,
        desc="encode+fuse",
    )
    return t


class FrameSample:
    """An evenly spread sample of at most ``size`` frames from a stream of unknown length:
    every ``stride``-th frame is kept, and when the sample is full every other one is
    dropped and the stride doubled (the views that object features are computed from)."""

    def __init__(self, size: int) -> None:
        self.size = max(1, size)
        self.stride = 1
        self.frames: list[Frame] = []
        self._seen = 0

    def add(self, frame: Frame) -> None:
        if self._seen % self.stride == 0:
            self.frames.append(frame)
            if len(self.frames) > self.size:
                self.frames = self.frames[::2]
                self.stride *= 2
        self._seen += 1


def describe_objects(
    scene: Scene,
    frames: Iterable[Frame],
    encoder: Encoder,
    config: AppearanceConfig | None = None,
) -> int:
    """Object features from object-centred views, and object names from them and the fused
    evidence (:mod:`insitu.scene.appearance`); returns the number of objects viewed."""
    text = encoder.encode_text([PROMPT_TEMPLATE.format(n) for n in scene.vocabulary.names])
    return add_object_features(scene, frames, encoder, text_embeddings=text, config=config)


def process_frames(
    frames: Iterable[Frame],
    encoder: Encoder,
    segmenter: Segmenter,
    *,
    fusion: FusionConfig | None = None,
    scene: SceneConfig | None = None,
    device=None,
    total: int | None = None,
    progress: bool = True,
    on_progress: ProgressFn | None = None,
) -> tuple[Scene, Volume, Timings]:
    """Everything from frames to a scene with objects (and their object-centred features,
    from an evenly spread sample of the frames)."""
    vol = semantic_volume(fusion or FusionConfig(), encoder, segmenter, device=device)
    sample = FrameSample(AppearanceConfig().candidate_frames)

    def kept(frames: Iterable[Frame]):
        for f in frames:
            sample.add(f)
            yield f

    timings = fuse_semantic(
        kept(frames),
        vol,
        encoder,
        segmenter,
        total=total,
        progress=progress,
        on_progress=on_progress,
    )
    sc = scene_from_volume(
        vol,
        segmenter.vocabulary,
        encoder_name=encoder.name,
        config=scene,
        timings=timings,
        on_progress=on_progress,
    )
    t0 = time.perf_counter()
    describe_objects(sc, sample.frames, encoder)
    timings.scene_s += time.perf_counter() - t0
    return sc, vol, timings


def scene_from_volume(
    volume: Volume,
    vocabulary: Vocabulary,
    *,
    encoder_name: str,
    config: SceneConfig | None = None,
    timings: Timings | None = None,
    on_progress: ProgressFn | None = None,
    release_volume: bool = False,
) -> Scene:
    """Post-processing, once per capture whatever ran the fusion: mesh, objects, scene.

    ``timings`` (when given) gets ``scene_s`` and is recorded in the scene's metadata.
    ``release_volume``: the volume is not needed afterwards: its arrays are freed once read
    (see :func:`~insitu.scene.build.build_scene`).
    """
    if on_progress is not None:
        on_progress(0.9, "scene")
    t0 = time.perf_counter()
    sc = build_scene(
        volume,
        vocabulary,
        encoder_name=encoder_name,
        config=config,
        release_volume=release_volume,
    )
    if timings is not None:
        timings.scene_s = time.perf_counter() - t0
        sc.meta["timings"] = timings.to_dict()
    if on_progress is not None:
        on_progress(1.0, "done")
    return sc
