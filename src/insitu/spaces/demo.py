"""The demo's user on day 1: remember the largest objects and name one, train the space's
in-situ model, diff day 2 against day 1 and carry the names over. ``insitu demo`` and the
server's demo space both play it, so both show a diff."""

from __future__ import annotations

from dataclasses import dataclass, field

from insitu.learn.train import TrainConfig, TrainResult
from insitu.spaces.labels import act
from insitu.spaces.learning import DiffRun, carry_over, diff_space, learn_space
from insitu.spaces.process import open_scene
from insitu.store import Label, Store

DEMO_REMEMBERED = 5
"""Objects the demo's user remembers on day 1 (the largest things)."""


@dataclass
class DemoUser:
    remembered: list[str]
    named: dict[str, str]
    training: TrainResult | None = None
    run: DiffRun | None = None
    carried: list[Label] = field(default_factory=list)


def play_demo_user(
    store: Store, space: str, day1: str, day2: str, *, config: TrainConfig | None = None
) -> DemoUser:
    """Teach, train, diff and carry over; nothing is learnt when day 1 has no objects."""
    _, scene = open_scene(store, space, day1)
    things = sorted(
        (o for o in scene.objects if not o.stuff), key=lambda o: o.n_voxels, reverse=True
    )[:DEMO_REMEMBERED]
    if not things:
        return DemoUser([], {})
    first = things[0]
    user = DemoUser([o.key for o in things], {first.key: f"my {first.class_name}"})
    act(store, space, day1, "rename", {"key": first.key, "name": user.named[first.key]})
    for o in things[1:]:
        act(store, space, day1, "remember", {"key": o.key})
    user.training = learn_space(store, space, [day1], config=config or TrainConfig(progress=False))
    user.run = diff_space(store, space, day1, day2)
    user.carried = carry_over(store, user.run)
    return user
