"""``/spaces/{space}/versions``: upload a capture (a processing job), list, get, delete."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Query, Request, Response, status
from starlette.concurrency import run_in_threadpool

from insitu.capture import READERS
from insitu.errors import ConfigError
from insitu.scene.io import read_up
from insitu.server.context import Ctx, ServerContext, StoreDep
from insitu.server.jobs import Reporter
from insitu.server.routers.jobs import job_public
from insitu.server.schemas import BINARY, JobPublic, VersionPublic, VersionsPublic
from insitu.server.settings import API_PREFIX
from insitu.server.uploads import (
    ARCHIVE_TYPES,
    new_upload_dir,
    prepare_capture,
    receive_archive,
    remove_upload,
)
from insitu.spaces import ProcessOptions, process_capture
from insitu.store import Job, Version

router = APIRouter(prefix="/spaces/{space}/versions", tags=["versions"])

_UPLOAD_BODY = {
    "requestBody": {
        "required": True,
        "description": "The capture: a zip or tar (optionally gz/bz2/xz) archive of a capture "
        f"folder in any supported format ({', '.join(READERS)}), as the raw body or as the "
        "file field 'file' of a multipart form. The raw body may be sent with any of the "
        f"archive content types {', '.join(ARCHIVE_TYPES)}; the schema names the generic "
        "one, which client generators turn into a file argument.",
        "content": {
            "application/octet-stream": BINARY,
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["file"],
                    "properties": {"file": {"type": "string", "format": "binary"}},
                }
            },
        },
    }
}


def version_public(v: Version, *, manifest: bool = False) -> VersionPublic:
    m: dict[str, Any] | None = None
    if manifest:
        m = dict(v.manifest)
        if isinstance(m.get("capture"), dict):  # where the server kept the upload: not public
            m["capture"] = {k: val for k, val in m["capture"].items() if k != "path"}
    return VersionPublic(
        space=v.space,
        name=v.name,
        index=v.index,
        capture_name=v.capture_name,
        created=v.created,
        n_objects=v.n_objects,
        up=None if (up := read_up(v.path)) is None else [round(float(x), 6) for x in up],
        manifest=m,
    )


def submit_processing(
    ctx: ServerContext,
    space: str,
    capture: Path,
    options: ProcessOptions,
    *,
    upload: Path | None,
    params: dict[str, Any],
) -> Job:
    """Queue the processing of the capture folder ``capture`` into the next version of
    ``space``; ``upload`` (the folder holding it) is removed when the job ends."""

    def work(report: Reporter) -> dict[str, Any]:
        # On Ray the workers load the encoder (once each, kept between jobs).
        encoder = None
        if ctx.fuse_backend is None:
            report(0.0, "load encoder")
            encoder = ctx.encoder_for(options.encoder)
        report(0.0, "fuse")

        def on_progress(fraction: float, stage: str) -> None:
            report(min(fraction, 0.95), "save" if stage == "done" else stage)

        v = process_capture(
            ctx.store,
            space,
            capture,
            options,
            encoder=encoder,
            backend=ctx.fuse_backend,
            progress=False,
            on_progress=on_progress,
            job=report.job_id,
        )
        return {"version": v.name, "n_objects": v.n_objects}

    def undo(result: dict[str, Any]) -> None:
        ctx.store.delete_version(space, result["version"])

    def cleanup() -> None:
        if upload is not None:
            remove_upload(upload)

    with ctx.locks.write(space):  # a delete of the space waits, then sees this job
        return ctx.jobs.submit(
            "process", space, work, params=params, cleanup=cleanup, on_cancelled=undo
        )


@router.post(
    "",
    status_code=status.HTTP_202_ACCEPTED,
    summary="Upload a capture; it is processed into the next version by a job",
    openapi_extra=_UPLOAD_BODY,
    responses={
        413: {"description": "Over the upload size limit"},
        415: {"description": "Not an archive"},
    },
)
async def upload_capture(
    space: str,
    request: Request,
    response: Response,
    ctx: Ctx,
    voxel_size_m: Annotated[float | None, Query(gt=0.001, le=1.0)] = None,
    stride: Annotated[int, Query(ge=1, le=1000)] = 1,
    max_frames: Annotated[int | None, Query(ge=1)] = None,
    max_depth_m: Annotated[float | None, Query(gt=0)] = None,
    min_confidence: Annotated[
        int, Query(ge=0, le=255, description="Drop depth below this confidence (ARKit 0/1/2).")
    ] = 1,
    color_scale: Annotated[
        float, Query(gt=0, le=4, description="Resize colour images by this factor.")
    ] = 1.0,
    intrinsics: Annotated[
        str | None,
        Query(
            max_length=200,
            description="Depth intrinsics 'fx,fy,cx,cy' for formats whose files have none (TUM).",
        ),
    ] = None,
    color_intrinsics: Annotated[
        str | None,
        Query(
            max_length=200,
            description="Colour-camera intrinsics 'fx,fy,cx,cy' (at the colour image's stored "
            "resolution) when colour is not registered to depth (7-Scenes: 525,525,320,240).",
        ),
    ] = None,
    format: Annotated[str | None, Query(description="Capture format (default: detect).")] = None,
    filename: Annotated[str, Query(max_length=255, description="Name for the capture.")] = "",
) -> JobPublic:
    """The archive is streamed to disk (size limit), extracted safely (no absolute paths,
    ``..``, links, or zip bombs) and every frame is read before anything is stored: a bad
    capture gets a 4xx naming the file and the problem. Then a ``process`` job is queued; its
    ``Location`` is in the response header and its result names the new version."""
    name = (await run_in_threadpool(ctx.store.get_space, space)).name
    if format is not None and format not in READERS:
        raise ConfigError(f"unknown capture format {format!r}; supported: {', '.join(READERS)}")
    options = ctx.process_options(
        voxel_size_m=voxel_size_m,
        stride=stride,
        max_frames=max_frames,
        max_depth_m=max_depth_m,
        min_confidence=min_confidence,
        color_scale=color_scale,
        intrinsics=_four_numbers(intrinsics, "intrinsics"),
        color_intrinsics=_four_numbers(color_intrinsics, "color_intrinsics"),
    )
    upload_id, folder = new_upload_dir(ctx.uploads)
    try:
        sent_name = await receive_archive(request, folder / "archive")
        root, summary = await run_in_threadpool(
            prepare_capture,
            folder / "archive",
            folder,
            filename=filename or sent_name,
            limits=ctx.archive_limits,
            options=options.capture,
            format=format,
            capture_limits=ctx.capture_limits,
        )
        params = {
            "upload": upload_id,
            "capture": root.name,
            **summary,
            "voxel_size_m": options.fusion.voxel_size_m,
            "encoder": options.encoder,
        }
        job = await run_in_threadpool(
            submit_processing, ctx, name, root, options, upload=folder, params=params
        )
    except BaseException:
        remove_upload(folder)
        raise
    response.headers["Location"] = f"{API_PREFIX}/jobs/{job.id}"
    return job_public(job)


def _four_numbers(text: str | None, field: str) -> tuple[float, float, float, float] | None:
    """``"fx,fy,cx,cy"`` -> four floats (checked further by CaptureOptions)."""
    if text is None:
        return None
    parts = [p.strip() for p in text.split(",")]
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        values = ()
    if len(values) != 4:
        raise ConfigError(f"{field} must be four numbers 'fx,fy,cx,cy', got {text[:60]!r}")
    return values  # type: ignore[return-value]


@router.get("", summary="List the versions of a space")
def list_versions(space: str, store: StoreDep) -> VersionsPublic:
    versions = [version_public(v) for v in store.list_versions(space)]
    return VersionsPublic(data=versions, count=len(versions))


@router.get("/{version}", summary="Get a version with its manifest")
def get_version(space: str, version: str, store: StoreDep) -> VersionPublic:
    """``version`` is ``v003``, ``3`` or ``latest``."""
    return version_public(store.get_version(space, version), manifest=True)


@router.delete("/{version}", status_code=status.HTTP_204_NO_CONTENT, summary="Delete a version")
def delete_version(space: str, version: str, ctx: Ctx) -> Response:
    """Deletes the version with its objects and labels; its number is never reused."""
    v = ctx.store.get_version(space, version)
    with ctx.locks.write(v.space):
        ctx.store.delete_version(v.space, v.name)
    ctx.scenes.evict(v.space, v.name)
    return Response(status_code=status.HTTP_204_NO_CONTENT)
