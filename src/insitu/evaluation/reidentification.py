"""Re-identification and version diff scored against a synthetic day-1 / day-2 pair.

:func:`teach_from_truth` plays the user on day 1 from the ground truth (each object's
fragments merged and remembered); :func:`score_diff` compares a diff of day 2 with the
changes :func:`insitu.synth.make_day2` recorded: precision / recall / F1 per state
(unchanged, moved, missing, new) and the displacement error of moved objects.
:func:`reid_metrics` runs both around training, for the evaluation report.
"""

from __future__ import annotations

import numpy as np

from insitu.evaluation.segmentation import voxel_instances
from insitu.learn import TrainConfig, TrainingSource, diff_versions, replay, train_model
from insitu.learn.diff import Diff
from insitu.learn.register import transform_points
from insitu.scene.scene import Scene
from insitu.synth import GroundTruth


def reid_metrics(
    day1: Scene,
    day2: Scene,
    gt1: GroundTruth,
    gt2: GroundTruth,
    *,
    seed: int = 0,
    time_budget_s: float = 60.0,
) -> dict:
    if gt2.changes is None:
        return {"available": False, "reason": "the second capture records no changes (not a day 2)"}
    actions, tracked = teach_from_truth(day1, gt1.room)
    if not tracked:
        return {"available": False, "reason": "no ground-truth object large enough to remember"}
    scene1, pers = replay(day1, actions)
    trained = train_model(
        TrainingSource(scene1, pers, "day1"),
        config=TrainConfig(seed=seed, time_budget_s=time_budget_s, progress=False),
    )
    diff = diff_versions(scene1, day2, trained.model, pers)
    scores = score_diff(diff, gt2.changes, tracked, day2, gt1.room, gt2.room)
    out = {"available": True, "remembered": len(tracked), "training_s": round(trained.seconds, 2)}
    for state, s in scores.items():
        if isinstance(s, dict) and "f1" in s:
            # Counts beside F1; a state absent from truth and prediction has no F1 (None).
            out[f"{state}_f1"] = None if s["f1"] is None else float(s["f1"])
            out[f"{state}_counts"] = f"{s['tp']} tp / {s['fp']} fp / {s['fn']} fn"
    errors = list((scores.get("displacement_error_m") or {}).values())
    if errors:
        out["moved_displacement_error_mm"] = 1000 * float(sum(errors) / len(errors))
    return out


def majority_instances(scene: Scene, room) -> dict[str, tuple[int, float]]:
    """Object key -> (its majority ground-truth instance id, the fraction of its voxels)."""
    gt = voxel_instances(scene, room)
    vo = np.asarray(scene.voxel_object)
    out = {}
    for o in scene.objects:
        ids, cnt = np.unique(gt[vo == o.object_id], return_counts=True)
        out[o.key] = (int(ids[cnt.argmax()]), float(cnt.max() / cnt.sum()))
    return out


def teach_from_truth(
    scene: Scene, room, *, min_voxels: int = 20
) -> tuple[list[dict], dict[str, int]]:
    """Actions that merge each ground-truth object's fragments and remember it.

    Objects whose merged size is under ``min_voxels`` are left out (a 30-voxel graph of
    them is mostly repeats: below what the model resolves at the scene's voxel size).

    Returns:
        the actions (``merge`` of all fragments, largest first, or ``remember``), and the
        remembered key -> ground-truth instance id.
    """
    things = {o.instance_id for o in room.objects}
    groups: dict[int, list[str]] = {}
    for key, (iid, _) in majority_instances(scene, room).items():
        if iid in things and not scene.object(key).stuff:
            groups.setdefault(iid, []).append(key)
    actions, tracked = [], {}
    for iid, keys in sorted(groups.items()):
        keys.sort(key=lambda k: -scene.object(k).n_voxels)
        if sum(scene.object(k).n_voxels for k in keys) < min_voxels:
            continue
        if len(keys) > 1:
            actions.append({"action": "merge", "keys": keys})
        else:
            actions.append({"action": "remember", "key": keys[0]})
        tracked[keys[0]] = iid
    return actions, tracked


def prf(tp: int, fp: int, fn: int) -> dict:
    """Counts with precision, recall and F1; a rate with nothing to count is None.

    A state that is neither in the truth nor predicted (tp = fp = fn = 0) has no F1: scoring
    it 1 would inflate every mean over rooms where the state does not occur. Precision
    without predictions and recall without truth are None likewise (F1 is then 0 when the
    other side has cases: all of them were missed or all were wrong)."""
    p = tp / (tp + fp) if tp + fp else None
    r = tp / (tp + fn) if tp + fn else None
    if tp + fp + fn == 0:
        f = None
    elif tp == 0:
        f = 0.0
    else:
        f = 2 * p * r / (p + r)
    return {"tp": tp, "fp": fp, "fn": fn, "precision": p, "recall": r, "f1": f}


def pooled_prf(scores: list[dict], states=("unchanged", "moved", "missing", "new")) -> dict:
    """Per state, :func:`prf` of the counts summed over several scored diffs."""
    return {s: prf(*(sum(sc[s][k] for sc in scores) for k in ("tp", "fp", "fn"))) for s in states}


def score_diff(
    diff: Diff,
    changes,
    tracked: dict[str, int],
    new_scene: Scene,
    day1_room,
    day2_room,
    *,
    min_new_voxels: int = 15,
) -> dict:
    """Per-state precision / recall / F1 and moved-object displacement errors.

    Args:
        diff: the diff to score.
        changes: :func:`insitu.synth.make_day2`'s change records.
        tracked: remembered old key -> ground-truth instance (from :func:`teach_from_truth`).
        new_scene: the scene the diff was computed on; day1_room, day2_room: the truth.
        min_new_voxels: added objects with fewer ground-truth surface voxels in the new
            scene are not counted (the diff does not report such small objects as new).
    """
    truth = {c.instance_id: c for c in changes}
    gt_state = {
        k: {"removed": "missing"}.get(truth[i].state, truth[i].state) for k, i in tracked.items()
    }
    pred_state = {o.key: o.state for o in diff.objects}
    out = {}
    for s in ("unchanged", "moved", "missing"):
        tp = sum(gt_state[k] == s and pred_state.get(k) == s for k in tracked)
        fp = sum(gt_state[k] != s and pred_state.get(k) == s for k in tracked)
        fn = sum(gt_state[k] == s and pred_state.get(k) != s for k in tracked)
        out[s] = prf(tp, fp, fn)
    gt_new = voxel_instances(new_scene, day2_room)
    counts = np.bincount(gt_new, minlength=max(truth) + 1)
    added = {
        c.instance_id
        for c in changes
        if c.state == "added" and counts[c.instance_id] >= min_new_voxels
    }
    major = majority_instances(new_scene, day2_room)
    hits = {major[n.key][0] for n in diff.new}
    fp = sum(major[n.key][0] not in added for n in diff.new)
    tp = len(added & hits)
    out["new"] = prf(tp, fp, len(added) - tp)
    pos1 = {o.instance_id: np.array(o.position) for o in day1_room.objects}
    errors = {}
    for k, i in tracked.items():
        c = truth[i]
        if c.state == "moved" and pred_state.get(k) == "moved":
            od = diff.object(k)
            p1 = pos1[i]
            p2 = p1 + np.array(c.displacement_m)
            errors[k] = float(np.linalg.norm(transform_points(od.motion, p1[None])[0] - p2))
    out["displacement_error_m"] = errors
    out["gt_state"] = gt_state
    out["pred_state"] = pred_state
    return out
