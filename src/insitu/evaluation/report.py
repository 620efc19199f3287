"""One evaluation report over every stage that exists; others say "not available"."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from insitu.capture import CaptureOptions, open_capture
from insitu.evaluation.reconstruction import reconstruction_metrics
from insitu.fusion import load_volume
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
    capture: str | Path, scene_dir: str | Path, *, options: CaptureOptions | None = None
) -> EvalReport:
    """Evaluate the scene in ``scene_dir`` (``insitu fuse`` output) against ``capture``'s GT."""
    gt = load_ground_truth(capture)
    reader = open_capture(capture, options)
    vol = load_volume(scene_dir)
    mesh = extract_mesh(vol)
    report = EvalReport()
    report.sections["reconstruction"] = reconstruction_metrics(
        mesh, gt.room, reader, voxel_m=vol.config.voxel_size_m
    )
    report.sections["segmentation"] = dict(NOT_AVAILABLE)
    report.sections["query"] = dict(NOT_AVAILABLE)
    report.sections["reidentification"] = dict(NOT_AVAILABLE)
    return report
