"""``/jobs``: list, get, cancel, and progress as Server-Sent Events."""

from __future__ import annotations

import json
import time
from collections.abc import AsyncIterator
from typing import Annotated

import anyio
from fastapi import APIRouter, Query, Request
from fastapi.responses import StreamingResponse
from starlette.concurrency import run_in_threadpool

from insitu.errors import ConfigError, NotFound
from insitu.server.context import Ctx, StoreDep
from insitu.server.errors import error_body
from insitu.server.schemas import JobPublic, JobsPublic
from insitu.store import JOB_STATES, Job

router = APIRouter(prefix="/jobs", tags=["jobs"])

KEEPALIVE_S = 15.0


def job_public(job: Job) -> JobPublic:
    return JobPublic(
        **{k: getattr(job, k) for k in JobPublic.model_fields if k != "finished"},
        finished=job.finished,
    )


@router.get("", summary="List jobs")
def list_jobs(
    store: StoreDep,
    space: Annotated[str | None, Query(description="Only this space's jobs.")] = None,
    state: Annotated[str | None, Query(description=f"One of {', '.join(JOB_STATES)}.")] = None,
    kind: Annotated[str | None, Query()] = None,
) -> JobsPublic:
    if state is not None and state not in JOB_STATES:
        raise ConfigError(f"state must be one of {', '.join(JOB_STATES)}, got {state[:40]!r}")
    jobs = [
        job_public(j)
        for j in store.list_jobs(space)
        if (state is None or j.state == state) and (kind is None or j.kind == kind)
    ]
    return JobsPublic(data=jobs, count=len(jobs))


@router.get("/{job_id}", summary="Get a job: state, progress (0-1), stage, error, result")
def get_job(job_id: str, store: StoreDep) -> JobPublic:
    return job_public(store.get_job(job_id))


@router.post("/{job_id}/cancel", summary="Cancel a queued or running job")
def cancel_job(job_id: str, ctx: Ctx) -> JobPublic:
    """A queued job never starts; a running one stops at its next progress step and what it
    made is discarded. 409 if the job has already finished."""
    return job_public(ctx.jobs.cancel(job_id))


@router.get(
    "/{job_id}/events",
    summary="Follow a job's progress (Server-Sent Events)",
    response_class=StreamingResponse,
    responses={200: {"content": {"text/event-stream": {}}, "description": "An event stream"}},
)
async def job_events(job_id: str, request: Request, ctx: Ctx) -> StreamingResponse:
    """A ``text/event-stream``: one ``data: <job as JSON>`` event now and on every change,
    until the job has finished (the last event has ``"finished": true``); comment lines keep
    an idle connection open. Send the bearer header (``fetch`` streaming, ``curl -N``)."""
    first = await run_in_threadpool(ctx.store.get_job, job_id)  # 404 before streaming
    interval = ctx.settings.sse_interval_s

    async def events() -> AsyncIterator[str]:
        job, last, quiet_since = first, None, time.monotonic()
        while True:
            seen = (job.state, job.progress, job.stage, job.updated)
            if seen != last:
                last, quiet_since = seen, time.monotonic()
                yield f"data: {json.dumps(job_public(job).model_dump(mode='json'))}\n\n"
                if job.finished:
                    return
            elif time.monotonic() - quiet_since > KEEPALIVE_S:
                quiet_since = time.monotonic()
                yield ": keepalive\n\n"
            await anyio.sleep(interval)
            if await request.is_disconnected():
                return
            try:
                job = await run_in_threadpool(ctx.store.get_job, job_id)
            except NotFound as exc:  # its space was deleted meanwhile
                yield f"event: error\ndata: {json.dumps(error_body('NotFound', str(exc)))}\n\n"
                return

    headers = {"Cache-Control": "no-cache", "X-Accel-Buffering": "no"}
    return StreamingResponse(events(), media_type="text/event-stream", headers=headers)
