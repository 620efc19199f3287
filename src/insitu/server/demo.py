"""``--demo``: the space ``demo`` as ``insitu demo`` makes it (the synthetic room's day 1 and
day 2 captures, processed into v000 and v001; day 1's largest objects remembered, the model
trained and the names carried over to day 2), by a background job on the first start; the
server is usable meanwhile."""

from __future__ import annotations

import contextlib
import logging
from typing import Any

from insitu.defaults import DEMO_SEED
from insitu.errors import Conflict, NotFound
from insitu.server.context import ServerContext
from insitu.server.jobs import Reporter
from insitu.spaces import process_capture
from insitu.store import Job

log = logging.getLogger("insitu.server")

DEMO_SPACE = "demo"


def ensure_demo(ctx: ServerContext) -> Job | None:
    """Queue the demo job unless the space ``demo`` has a version or a job under way (a
    demo job cut off by a crash is simply queued again on the next start)."""
    try:
        if ctx.store.get_space(DEMO_SPACE).n_versions > 0:
            return None
        if any(not j.finished for j in ctx.store.list_jobs(DEMO_SPACE)):
            return None
    except NotFound:
        with contextlib.suppress(Conflict):
            ctx.store.create_space(
                DEMO_SPACE, description="synthetic room (insitu demo): day 1 and day 2"
            )
    folder = ctx.settings.server_dir / "demo"
    options = ctx.process_options()
    frames = ctx.settings.demo_frames

    def work(report: Reporter) -> dict[str, Any]:
        from insitu.spaces.demo import play_demo_user
        from insitu.synth.demo import demo_captures

        report(0.0, "render synthetic captures")
        made = demo_captures(folder, DEMO_SEED, frames)
        captures = [made.day1, made.day2]
        report(0.0, "load encoder")
        encoder = ctx.encoder_for(options.encoder)
        versions = []
        for i, capture in enumerate(captures):

            def on_progress(fraction: float, stage: str, i=i) -> None:
                part = min(fraction, 0.95)
                report((i + part) / len(captures), "save" if stage == "done" else stage)

            v = process_capture(
                ctx.store,
                DEMO_SPACE,
                capture,
                options,
                encoder=encoder,
                progress=False,
                on_progress=on_progress,
            )
            versions.append(v.name)
        report(0.96, "remember, train, diff")
        with ctx.locks.write(DEMO_SPACE):
            user = play_demo_user(ctx.store, DEMO_SPACE, versions[0], versions[1])
        return {
            "version": versions[0],
            "versions": versions,
            "remembered": user.remembered,
            "carried_over": len(user.carried),
        }

    params = {"demo": True, "frames": frames, "seed": DEMO_SEED, "encoder": options.encoder}
    job = ctx.jobs.submit("process", DEMO_SPACE, work, params=params)
    log.info("creating the demo space %r (job %s)", DEMO_SPACE, job.id)
    return job
