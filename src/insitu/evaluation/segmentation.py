"""Object segmentation against ground-truth instances, in surface voxels."""

from __future__ import annotations

import numpy as np

from insitu.scene.scene import Scene
from insitu.synth import Room, label_points

STRUCTURE = ("floor", "wall", "ceiling")


def voxel_instances(scene: Scene, room: Room) -> np.ndarray:
    """(N,) GT instance id of every surface voxel (0 = none)."""
    centres = np.asarray(scene.voxel_coords, dtype=np.float64) * scene.voxel_size_m
    return label_points(room, centres, max_dist_m=1.5 * scene.voxel_size_m)


def segmentation_metrics(scene: Scene, room: Room, *, iou_threshold: float = 0.5) -> dict:
    """Per-instance best-match IoU over the room's objects (not floor, walls, ceiling).

    Over-segmentation: GT objects overlapped (IoU >= 0.1) by two or more predicted objects.
    Under-segmentation: predicted objects overlapping two or more GT objects.
    """
    gt = voxel_instances(scene, room)
    pred = np.asarray(scene.voxel_object)
    things = {o.instance_id: o.class_name for o in room.objects}
    pred_things = {o.object_id for o in scene.objects if not o.stuff}
    if not things:
        return {"available": False, "reason": "room has no objects"}
    # Intersection counts via one bincount over (gt, pred) pairs.
    ng, npred = int(gt.max()) + 1, len(scene.objects) + 1
    inter = np.bincount(gt * npred + pred, minlength=ng * npred).reshape(ng, npred)
    gt_size, pred_size = inter.sum(1), inter.sum(0)
    union = gt_size[:, None] + pred_size[None, :] - inter
    iou = np.where(union > 0, inter / np.maximum(union, 1), 0.0)
    iou[:, 0] = 0  # "no object" is never a match
    per_instance = {}
    for iid, cls in sorted(things.items()):
        if iid >= ng or gt_size[iid] == 0:
            per_instance[iid] = {"class": cls, "iou": 0.0, "gt_voxels": 0, "seen": False}
            continue
        j = int(iou[iid].argmax())
        per_instance[iid] = {
            "class": cls,
            "iou": float(iou[iid, j]),
            "gt_voxels": int(gt_size[iid]),
            "matched": scene.objects[j - 1].key if j > 0 else None,
            "seen": True,
        }
    seen = [v for v in per_instance.values() if v["seen"]]
    tp = sum(v["iou"] >= iou_threshold for v in seen)
    thing_ids = [i for i in things if i < ng]
    over = (
        sum(int((iou[i, list(pred_things)] >= 0.1).sum() >= 2) for i in thing_ids)
        if pred_things
        else 0
    )
    under = sum(int((iou[thing_ids, j] >= 0.1).sum() >= 2) for j in pred_things) if thing_ids else 0
    return {
        "available": True,
        "gt_objects_seen": len(seen),
        "predicted_objects": len(pred_things),
        "mean_iou": float(np.mean([v["iou"] for v in seen])) if seen else 0.0,
        "precision@0.5": tp / max(1, len(pred_things)),
        "recall@0.5": tp / max(1, len(seen)),
        "over_segmented": over,
        "under_segmented": under,
        "per_instance": {str(k): v for k, v in per_instance.items()},
    }
