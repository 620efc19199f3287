"""Re-identification and version diff against a synthetic day-1 / day-2 pair.

The user is played from the ground truth (each GT object's fragments merged and remembered on
day 1), the in-situ model is trained on that, and the diff of day 2 against day 1 is scored
against the changes the generator recorded: precision / recall / F1 per state.
"""

from __future__ import annotations

from insitu.learn import TrainConfig, TrainingSource, diff_versions, replay, train_model
from insitu.learn.evaluate import score_diff, teach_from_truth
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
