"""Object-level features from object-centred views (as ConceptGraphs does).

A dense feature map's cell sees a patch of a whole-room image; an ImageNet classifier or CLIP
recognises an object far better from an image centred on it, which is what they were trained
on. For every object (not stuff) this module

1. picks its best few frames: the object's voxels are projected into candidate frames and
   depth-tested (a voxel hidden behind something nearer does not count); a view scores by
   how much of the object it sees, how large and how central it appears;
2. crops each view around the visible voxels with a margin, and encodes the crop whole
   (:func:`insitu.models.crops.encode_regions`);
3. averages the crop embeddings into the object's feature, stored with the scene
   (``Scene.object_features``), and names the object again from both kinds of evidence.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
import torch

from insitu.capture.frame import Frame
from insitu.models.crops import encode_regions
from insitu.scene import calibrate as cal
from insitu.scene.scene import Scene, assign_keys, object_feature_sums


@dataclass(frozen=True)
class AppearanceConfig:
    """How objects are viewed and encoded."""

    views_per_object: int = 2
    """Best views encoded per object."""
    max_views: int = 128
    """At most this many views are encoded per scene (larger objects first): each costs a
    forward pass of the encoder (about 60 ms for the bridge on this project's 2-core CPU)."""
    candidate_frames: int = 60
    """At most this many frames, evenly spread over the capture, are considered."""
    points_per_object: int = 96
    """Voxels sampled per object for the visibility test."""
    min_visible: float = 0.3
    """A view must see at least this share of the object's sampled voxels."""
    margin: float = 0.2
    """Crop margin, as a share of the visible box's side, on every side."""
    min_crop_px: int = 32
    """Crops are at least this many pixels wide and high."""
    depth_tolerance_m: float = 0.06
    """A voxel is visible where the depth image is no nearer than this in front of it."""
    evidence_weight: float = 0.0
    """Weight of the crop evidence against the pooled surface feature when naming objects
    (log-probabilities added with this factor); 0: objects are named by their pooled
    surface feature alone, and the crops serve search (``Scene.object_features``). The
    bridge's classification of whole crops named ScanNet's objects worse than their pooled
    features (scene0000, scannet20 mIoU 0.11 against 0.19 on its own), and adding it at 0.5
    lowered the pooled naming on every variant of the scene's segmentation measured (mean
    0.183 to 0.163 over four); on the demo room search top-1 is 0.56 either way."""


@dataclass
class View:
    frame: int
    """Index into the candidate frames."""
    box: tuple[int, int, int, int]
    """(x0, y0, x1, y1) crop in colour pixels, end exclusive."""
    score: float
    image: np.ndarray | None = field(default=None, repr=False, compare=False)
    """The frame's colour image (H, W, 3) uint8, shared by the views of one frame."""


def select_views(
    scene: Scene,
    frames: Iterable[Frame],
    config: AppearanceConfig | None = None,
    *,
    crop: bool = False,
) -> dict[int, list[View]]:
    """Best views per thing object id (objects never seen well enough have none).

    ``frames`` are read once, in order (a generator reading them from disk will do): a
    view keeps its frame's colour image, and only the best views per object are kept, so
    the frames' depth and the images no view needs are freed as the pass goes on.
    ``crop``: a view keeps only its box of the image (``box`` then spans the whole crop),
    for encoders that embed the crop alone: up to a hundred views' whole frames were the
    largest arrays of the object views."""
    cfg = config or AppearanceConfig()
    rng = np.random.default_rng(0)
    vo = np.asarray(scene.voxel_object)
    # Each object's voxels, in index order, from one sort.
    order = np.argsort(vo, kind="stable")
    bounds = np.searchsorted(vo[order], np.arange(len(scene.objects) + 2))
    ids, pts = [], []
    for o in scene.objects:
        if o.stuff:
            continue
        idx = order[bounds[o.object_id] : bounds[o.object_id + 1]]
        if len(idx) > cfg.points_per_object:
            idx = rng.choice(idx, cfg.points_per_object, replace=False)
        ids.append(np.full(len(idx), o.object_id))
        pts.append(np.asarray(scene.voxel_coords)[idx].astype(np.float64) * scene.voxel_size_m)
    if not ids:
        return {}
    owner, points = np.concatenate(ids), np.concatenate(pts)
    n_obj = len(scene.objects) + 1
    sampled = np.bincount(owner, minlength=n_obj)
    best: dict[int, list[View]] = {}
    for fi, frame in enumerate(frames):
        for oid, view in _frame_views(frame, points, owner, sampled, fi, cfg).items():
            view.image = frame.rgb
            if crop:
                x0, y0, x1, y1 = view.box
                view.image = np.ascontiguousarray(frame.rgb[y0:y1, x0:x1])
                view.box = (0, 0, x1 - x0, y1 - y0)
            views = best.setdefault(oid, [])
            views.append(view)
            views.sort(key=lambda v: -v.score)  # stable: the earlier frame wins a tie
            del views[cfg.views_per_object :]
    size = {o.object_id: o.n_voxels for o in scene.objects}
    kept, budget = {}, cfg.max_views
    for oid in sorted(best, key=lambda k: -size[k]):
        if budget < len(best[oid]):
            break
        kept[oid] = best[oid]
        budget -= len(best[oid])
    return kept


def _frame_views(frame: Frame, pts, owner, sampled, fi: int, cfg: AppearanceConfig) -> dict:
    """The views one frame gives of every object it sees well enough."""
    T_cam_world = np.linalg.inv(frame.T_world_cam)
    cam = pts @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    z = cam[:, 2]
    dh, dw = frame.depth.shape
    with np.errstate(divide="ignore", invalid="ignore"):
        uvd = cam @ frame.K_depth.T
        ud, vd = uvd[:, 0] / uvd[:, 2], uvd[:, 1] / uvd[:, 2]
    inside = (z > 0.05) & (ud >= 0) & (ud <= dw - 1) & (vd >= 0) & (vd <= dh - 1)
    d = np.zeros(len(pts), np.float32)
    d[inside] = frame.depth[np.rint(vd[inside]).astype(int), np.rint(ud[inside]).astype(int)]
    # Depth test: nothing nearer than the voxel (beyond the tolerance) along its ray.
    visible = inside & (d > 0) & (d >= z - cfg.depth_tolerance_m)
    n_obj = len(sampled)
    share = np.bincount(owner[visible], minlength=n_obj) / np.maximum(sampled, 1)
    good = np.flatnonzero(share >= cfg.min_visible)
    if len(good) == 0:
        return {}
    # Where the visible voxels fall in the colour image: per-object boxes.
    sel = visible & np.isin(owner, good)
    cc = cam[sel] @ frame.T_color_depth[:3, :3].T + frame.T_color_depth[:3, 3]
    uvc = cc @ frame.K_color.T
    u, v, o = uvc[:, 0] / uvc[:, 2], uvc[:, 1] / uvc[:, 2], owner[sel]
    lo_u, lo_v = np.full(n_obj, np.inf), np.full(n_obj, np.inf)
    hi_u, hi_v = np.full(n_obj, -np.inf), np.full(n_obj, -np.inf)
    np.minimum.at(lo_u, o, u)
    np.minimum.at(lo_v, o, v)
    np.maximum.at(hi_u, o, u)
    np.maximum.at(hi_v, o, v)
    H, W = frame.rgb.shape[:2]
    out = {}
    for oid in good:
        x0, x1, y0, y1 = lo_u[oid], hi_u[oid], lo_v[oid], hi_v[oid]
        m = cfg.margin * max(x1 - x0, y1 - y0)
        box = _clip_box(x0 - m, y0 - m, x1 + m, y1 + m, W, H, cfg.min_crop_px)
        if box is None:
            continue
        # Larger and more central views are better; a box cut by the image border less so.
        area = (box[2] - box[0]) * (box[3] - box[1]) / (W * H)
        centre = np.array([(x0 + x1) / 2 / W - 0.5, (y0 + y1) / 2 / H - 0.5])
        central = 1.0 - min(1.0, 2 * float(np.abs(centre).max()))
        score = share[oid] * min(area, 0.5) ** 0.5 * (0.5 + 0.5 * central)
        out[int(oid)] = View(fi, box, float(score))
    return out


def _clip_box(x0, y0, x1, y1, W, H, min_px):
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    w, h = max(x1 - x0, min_px), max(y1 - y0, min_px)
    x0, x1 = int(max(0, np.floor(cx - w / 2))), int(min(W, np.ceil(cx + w / 2)))
    y0, y1 = int(max(0, np.floor(cy - h / 2))), int(min(H, np.ceil(cy + h / 2)))
    if x1 - x0 < min_px // 2 or y1 - y0 < min_px // 2:
        return None
    return x0, y0, x1, y1


def add_object_features(
    scene: Scene,
    frames: Iterable[Frame],
    encoder,
    *,
    text_embeddings: np.ndarray | torch.Tensor | None = None,
    config: AppearanceConfig | None = None,
) -> int:
    """Encode each thing object's best views into ``scene.object_features`` and name the
    objects from their pooled surface feature and their views together; returns the number
    of objects viewed.

    ``text_embeddings``: (C, D) prompts of the scene's vocabulary in the encoder's space (for
    naming); without them, names stay as they are.
    """
    cfg = config or AppearanceConfig()
    views = select_views(scene, frames, cfg, crop=hasattr(encoder, "encode_images"))
    images, boxes, owners = [], [], []
    for oid, vs in views.items():
        for v in vs:
            images.append(v.image)
            boxes.append(v.box)
            owners.append(oid)
    K = len(scene.objects)
    feats = np.zeros((K + 1, encoder.dim), np.float32)
    if images:
        emb = encode_regions(encoder, images, boxes).float().numpy()
        np.add.at(feats, np.asarray(owners), emb)
        norm = np.linalg.norm(feats, axis=1, keepdims=True)
        feats = np.where(norm > 0, feats / np.maximum(norm, 1e-12), 0).astype(np.float32)
    scene.object_features = feats.astype(np.float16)
    if text_embeddings is not None:
        temperature = float(getattr(encoder, "zero_shot_temperature", 0.01))
        name_objects(scene, text_embeddings, temperature=temperature, config=cfg)
    return len(views)


def _softmax(logits: np.ndarray) -> np.ndarray:
    p = np.exp(logits - logits.max(1, keepdims=True))
    return p / p.sum(1, keepdims=True)


def name_objects(
    scene: Scene,
    text_embeddings: np.ndarray | torch.Tensor,
    *,
    temperature: float,
    config: AppearanceConfig | None = None,
) -> None:
    """Name every thing object by its pooled evidence: the mean feature of its surface
    voxels classified against the vocabulary's prompts as one object (as OpenScene and
    ConceptGraphs classify fused 3D features), plus its views' evidence where it was viewed
    (log-probabilities added with ``evidence_weight``, 0 by default). Both are calibrated over the scene's
    thing objects weighted by their size (:mod:`insitu.scene.calibrate`), so a prompt that is
    close to every object (a hub) does not name them all.

    Pooling the features first averages out the noise of single cells before the softmax;
    the mean of per-voxel probabilities (what the segments are named by) lets a few
    confident cells of a hub class outvote the object's consistent but weaker evidence.

    The pooled features come from :func:`object_feature_sums`: ``scene.object_sums`` when
    the scene holds them (processing sets them before the voxel features leave memory for
    the object views), so the voxel features are not read then."""
    cfg = config or AppearanceConfig()
    vocab = scene.vocabulary
    things = ~np.asarray(vocab.stuff)
    objs = [o for o in scene.objects if not o.stuff]
    if not objs or not things.any():
        return
    T = np.asarray(text_embeddings, dtype=np.float32)
    vo = np.asarray(scene.voxel_object, dtype=np.int64)
    K = len(scene.objects) + 1
    sums = object_feature_sums(scene).astype(np.float64)
    size = np.bincount(vo, minlength=K).astype(np.float64)
    ids = np.array([o.object_id for o in objs])
    pooled = sums[ids] / np.maximum(np.linalg.norm(sums[ids], axis=1, keepdims=True), 1e-12)
    weight = size[ids]

    def calibrated(f: np.ndarray, rows: np.ndarray) -> np.ndarray:
        logits = f @ T.T / temperature
        logits[:, ~things] = -np.inf
        p = _softmax(logits)
        prior = cal.class_prior(p[rows], weight[rows])
        return cal.calibrate(p, prior)

    score = np.log(np.maximum(calibrated(pooled, np.ones(len(ids), bool)), 1e-9))
    views = (
        np.asarray(scene.object_features, dtype=np.float32)[ids]
        if (scene.object_features is not None)
        else np.zeros((len(ids), T.shape[1]), np.float32)
    )
    viewed = np.abs(views).sum(1) > 0
    q_pooled = np.exp(score)
    q_crop = None
    if viewed.any() and cfg.evidence_weight > 0:
        q_crop = calibrated(views, viewed)
        score[viewed] += cfg.evidence_weight * np.log(np.maximum(q_crop[viewed], 1e-9))
    score[:, ~things] = -np.inf
    best = score.argmax(1)
    for row, o in enumerate(objs):
        cls = int(best[row])
        o.class_index, o.class_name = cls, vocab.names[cls]
        # The evidence the name came from: the views' where they count, else the pooled.
        crop = q_crop is not None and viewed[row]
        o.score = float(q_crop[row, cls] if crop else q_pooled[row, cls])
    assign_keys(scene.objects)  # keys follow the new names
    cls_of = np.array([-1] + [o.class_index for o in scene.objects], dtype=np.int16)
    scene.voxel_class = np.where(vo > 0, cls_of[vo], scene.voxel_class).astype(np.int16)
    vobj = np.asarray(scene.vertex_object)
    scene.vertex_class = np.where(vobj > 0, cls_of[vobj], scene.vertex_class).astype(np.int16)
