"""In-situ learning: start training (a job) and the model's status."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Response, status

from insitu.errors import Conflict
from insitu.learn.train import TrainConfig
from insitu.server.context import Ctx, ServerContext
from insitu.server.jobs import Reporter
from insitu.server.routers.jobs import job_public
from insitu.server.schemas import JobPublic, ModelPublic, TrainCreate
from insitu.server.settings import API_PREFIX
from insitu.spaces.learning import learn_space, training_summary, training_versions
from insitu.spaces.learning import model_status as space_model_status
from insitu.store import Job

router = APIRouter(prefix="/spaces/{space}", tags=["learn"])


@router.post("/learn", status_code=status.HTTP_202_ACCEPTED, summary="Train the in-situ model")
def start_training(
    space: str, ctx: Ctx, response: Response, body: TrainCreate | None = None
) -> JobPublic:
    """Queues a ``train`` job on the space's remembered, renamed and merged objects (the
    active labels of every version, or of ``versions``). It fine-tunes the space's previous
    model when there is one; follow it at ``Location`` (``/jobs/{id}``, with ``/events``).
    Its result: epochs, accuracy, loss, seconds, stopped, classes, versions, fine_tuned.

    409 when nothing is remembered, renamed or merged, or while the space is training."""
    body = body or TrainCreate()
    job = submit_training(ctx, space, body)
    response.headers["Location"] = f"{API_PREFIX}/jobs/{job.id}"
    return job_public(job)


def submit_training(ctx: ServerContext, space: str, body: TrainCreate) -> Job:
    """Queue the space's ``train`` job (:func:`insitu.spaces.learn_space` on the server's
    scene cache, model cache and space lock); what would make it fail at once (nothing to
    learn, unknown versions, a train job under way) is answered now."""
    name = ctx.store.get_space(space).name
    with ctx.locks.write(name):
        busy = [j.id for j in ctx.store.list_jobs(name) if j.kind == "train" and not j.finished]
        if busy:
            raise Conflict(f"space {name!r} is already training (job {busy[0]}); wait or cancel it")
        todo = training_versions(ctx.store, name, body.versions)
        extra: dict[str, Any] = {}
        if body.max_epochs is not None:
            extra["max_epochs"] = body.max_epochs
        if body.time_budget_s is not None:
            extra["time_budget_s"] = body.time_budget_s
        config = TrainConfig(device=ctx.settings.device, progress=False, **extra)

        def work(report: Reporter) -> dict[str, Any]:
            result = learn_space(
                ctx.store,
                name,
                todo,
                config=config,
                on_progress=report,
                scene_of=ctx.scenes.scene,
                write_lock=ctx.locks.write,
                cache=ctx.models,
            )
            return training_summary(result)

        params = {
            "versions": todo,
            "max_epochs": body.max_epochs,
            "time_budget_s": body.time_budget_s,
        }
        return ctx.jobs.submit("train", name, work, params=params)


@router.get("/model", summary="The in-situ model's status")
def model_status(space: str, ctx: Ctx) -> ModelPublic:
    """``trained: false`` (200) when the space has no model yet; else when and from which
    versions it was trained, its last epoch's accuracy and its classes (the remembered
    objects: label, name, key, class, version)."""
    return ModelPublic(**space_model_status(ctx.store, space))
