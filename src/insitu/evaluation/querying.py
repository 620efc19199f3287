"""Search quality against ground truth: does a class name light up that class?"""

from __future__ import annotations

import numpy as np

from insitu.query import SceneSearch
from insitu.scene.scene import Scene
from insitu.synth import Room, label_points


def query_metrics(scene: Scene, room: Room, encoder) -> dict:
    """For each GT object class used as the query text:

    - ``precision@top``: R-precision of the heat map, the share of the top-k vertices by
      standardised similarity that lie on that class, with k = the number of vertices that do;
    - ``top1``: whether the best-ranked object's voxels are mostly of that class.
    """
    inst = label_points(
        room, np.asarray(scene.mesh.vertices, np.float64), max_dist_m=1.5 * scene.voxel_size_m
    )
    inst_class = {o.instance_id: o.class_name for o in room.all_objects()}
    vclass = np.array([inst_class.get(int(i), "") for i in inst])
    vox_inst = label_points(
        room,
        np.asarray(scene.voxel_coords, np.float64) * scene.voxel_size_m,
        max_dist_m=1.5 * scene.voxel_size_m,
    )
    search = SceneSearch(scene, encoder)
    classes = sorted({o.class_name for o in room.objects})
    per_class = {}
    for cls in classes:
        k = int(np.sum(vclass == cls))
        if k == 0:
            continue  # never observed
        res = search(cls)
        top = np.argsort(-np.nan_to_num(res.z, nan=-np.inf))[:k]
        precision = float(np.mean(vclass[top] == cls))
        top1 = False
        if res.objects:
            oid = scene.object(res.objects[0].key).object_id
            members = vox_inst[np.asarray(scene.voxel_object) == oid]
            names = [inst_class.get(int(i), "") for i in members]
            top1 = bool(names) and max(set(names), key=names.count) == cls
        per_class[cls] = {"precision@top": precision, "top1": top1}
    if not per_class:
        return {"available": False, "reason": "no GT object class was observed"}
    return {
        "available": True,
        "classes": len(per_class),
        "mean_precision@top": float(np.mean([v["precision@top"] for v in per_class.values()])),
        "top1_accuracy": float(np.mean([v["top1"] for v in per_class.values()])),
        "per_class": per_class,
    }
