"""One evaluation report over every stage that exists; others say "not available"."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from insitu.capture import CaptureOptions, open_capture
from insitu.errors import InsituError
from insitu.evaluation.querying import query_metrics
from insitu.evaluation.reconstruction import reconstruction_metrics
from insitu.evaluation.segmentation import segmentation_metrics
from insitu.fusion import load_volume
from insitu.models.registry import load_encoder
from insitu.scene.io import load_scene
from insitu.scene.mesh import extract_mesh
from insitu.synth import load_ground_truth

NOT_AVAILABLE = {"available": False, "reason": "stage not built yet"}


@dataclass
class EvalReport:
    sections: dict[str, dict] = field(default_factory=dict)

    def to_json(self) -> str:
        return json.dumps(self.sections, indent=2)

    def table(self) -> str:
        lines = []
        for name, metrics in self.sections.items():
            lines.append(f"{name}")
            if not metrics.get("available", True):
                lines.append(f"  not available ({metrics.get('reason', '')})")
                continue
            for k, v in metrics.items():
                if k == "available":
                    continue
                lines.append(f"  {k:<28} {v:.4g}" if isinstance(v, float) else f"  {k:<28} {v}")
        return "\n".join(lines)


def evaluate(
    capture: str | Path,
    scene_dir: str | Path,
    *,
    options: CaptureOptions | None = None,
    encoder=None,
    day2_capture: str | Path | None = None,
    day2_scene_dir: str | Path | None = None,
) -> EvalReport:
    """Evaluate a scene folder against ``capture``'s ``ground_truth.json``.

    ``scene_dir`` is either ``insitu fuse`` output (a volume: reconstruction only) or a
    processed scene (``scene.json``: also segmentation, and search when ``encoder`` is given
    or the scene's encoder can be loaded). With a day-2 capture and its processed scene,
    also re-identification and the version diff.
    """
    gt = load_ground_truth(capture)
    reader = open_capture(capture, options)
    scene_dir = Path(scene_dir)
    report = EvalReport()
    scene = None
    if (scene_dir / "scene.json").is_file():
        scene = load_scene(scene_dir)
        mesh = scene.mesh
        voxel = scene.voxel_size_m
    else:
        vol = load_volume(scene_dir)
        mesh, voxel = extract_mesh(vol), vol.config.voxel_size_m
    report.sections["reconstruction"] = reconstruction_metrics(mesh, gt.room, reader, voxel_m=voxel)
    if scene is None:
        report.sections["segmentation"] = dict(
            NOT_AVAILABLE, reason="no objects: fused volume only"
        )
        report.sections["query"] = dict(NOT_AVAILABLE, reason="no features: fused volume only")
    else:
        seg = segmentation_metrics(scene, gt.room)
        seg.pop("per_instance", None)
        report.sections["segmentation"] = seg
        if encoder is None:
            try:
                encoder = load_encoder(scene.encoder_name)
            except InsituError as exc:
                encoder = None
                report.sections["query"] = dict(NOT_AVAILABLE, reason=str(exc))
        if encoder is not None:
            q = query_metrics(scene, gt.room, encoder)
            q.pop("per_class", None)
            report.sections["query"] = q
    if scene is None or day2_capture is None or day2_scene_dir is None:
        report.sections["reidentification"] = dict(
            NOT_AVAILABLE, reason="needs a processed day-1 scene and a day-2 capture and scene"
        )
    else:
        from insitu.evaluation.reidentification import reid_metrics

        report.sections["reidentification"] = reid_metrics(
            scene, load_scene(day2_scene_dir), gt, load_ground_truth(day2_capture)
        )
    return report
