"""The demo's synthetic room: day 1 and day 2 captures of one seeded room (two objects moved,
one removed, one added), written once and reused (``insitu demo`` and ``insitu serve --demo``
make the same room from the same seed)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from insitu.defaults import DEMO_SEED
from insitu.synth.day2 import ObjectChange, make_day2
from insitu.synth.effects import SensorEffects
from insitu.synth.generate import make_room
from insitu.synth.writer import write_capture


@dataclass(frozen=True)
class DemoCaptures:
    day1: Path
    day2: Path
    n_objects: int
    changes: tuple[ObjectChange, ...]

    def summary(self) -> str:
        count = {s: sum(c.state == s for c in self.changes) for s in ("moved", "removed", "added")}
        return (
            f"{self.n_objects} objects; day 2 moves {count['moved']}, removes "
            f"{count['removed']}, adds {count['added']}"
        )


def demo_captures(out: str | Path, seed: int = DEMO_SEED, frames: int = 60) -> DemoCaptures:
    """Write (unless already there) the demo room's two captures under ``out/captures``."""
    out = Path(out)
    room = make_room(seed, n_objects=12)
    day2, changes = make_day2(room, seed + 1, n_moved=2, n_removed=1, n_added=1)
    effects = SensorEffects.realistic()
    paths = {}
    for name, r, ch in (("day1", room, None), ("day2", day2, changes)):
        paths[name] = out / "captures" / name
        if not (paths[name] / "ground_truth.json").is_file():
            write_capture(
                r,
                paths[name],
                n_frames=frames,
                seed=seed,
                effects=effects,
                changes=ch,
                overwrite=True,
            )
    return DemoCaptures(paths["day1"], paths["day2"], len(room.objects), tuple(changes))
