"""In-situ learning: start training (a job) and the model's status."""

from __future__ import annotations

from fastapi import APIRouter, Response, status

from insitu.server import learning
from insitu.server.context import Ctx
from insitu.server.routers.jobs import job_public
from insitu.server.schemas import JobPublic, ModelPublic, TrainCreate
from insitu.server.settings import API_PREFIX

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
    job = learning.submit_training(
        ctx,
        space,
        versions=body.versions,
        max_epochs=body.max_epochs,
        time_budget_s=body.time_budget_s,
    )
    response.headers["Location"] = f"{API_PREFIX}/jobs/{job.id}"
    return job_public(job)


@router.get("/model", summary="The in-situ model's status")
def model_status(space: str, ctx: Ctx) -> ModelPublic:
    """``trained: false`` (200) when the space has no model yet; else when and from which
    versions it was trained, its last epoch's accuracy and its classes (the remembered
    objects: label, name, key, class, version)."""
    return ModelPublic(**learning.model_status(ctx, space))
