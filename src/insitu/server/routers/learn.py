"""In-situ learning: start training (a job) and the model's status."""

from __future__ import annotations

from fastapi import APIRouter, status

from insitu.server.context import Ctx
from insitu.server.errors import NotImplementedYet
from insitu.server.schemas import JobPublic, ModelPublic, TrainCreate

router = APIRouter(prefix="/spaces/{space}", tags=["learn"])

_MISSING = (
    "in-situ learning is not available in this build yet (insitu.learn has no training "
    "entry point the server can call); the user actions are stored and will be learnt from"
)


@router.post("/learn", status_code=status.HTTP_202_ACCEPTED, summary="Train the in-situ model")
def start_training(space: str, ctx: Ctx, body: TrainCreate | None = None) -> JobPublic:
    """Queues a ``train`` job on the space's remembered, renamed and merged objects."""
    ctx.store.get_space(space)
    raise NotImplementedYet(_MISSING)


@router.get("/model", summary="The in-situ model's status")
def model_status(space: str, ctx: Ctx) -> ModelPublic:
    ctx.store.get_space(space)
    raise NotImplementedYet(_MISSING)
