"""Request and response bodies: ``XCreate`` (what a client sends), ``XPublic`` (what it gets),
``XsPublic`` (a list: ``{"data": [...], "count": n}``)."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StringConstraints

SPACE_NAME = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$"
Name = Annotated[
    str,
    StringConstraints(
        strip_whitespace=True, min_length=1, max_length=64, pattern=r"^[^\x00-\x1f\x7f]+$"
    ),
]
"""A user's name for an object: 1-64 printable characters."""


BINARY: dict[str, Any] = {"schema": {"type": "string", "format": "binary"}}
"""OpenAPI content entry of a binary body (a file, for client generators)."""


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ErrorPublic(BaseModel):
    error: str = Field(description="Kind of error, e.g. NotFound, ValidationError, TooLarge.")
    detail: str = Field(description="What was wrong, in words.")


# -- spaces ----------------------------------------------------------------------------------


class SpaceCreate(Strict):
    name: str = Field(
        pattern=SPACE_NAME,
        description="1-64 letters, digits, '.', '_', '-'; starts with a letter or digit; "
        "unique regardless of case.",
        examples=["office"],
    )
    description: str = Field("", max_length=2000)


class SpacePublic(BaseModel):
    name: str
    description: str
    created: datetime
    n_versions: int


class SpacesPublic(BaseModel):
    data: list[SpacePublic]
    count: int


# -- versions ----------------------------------------------------------------------------------


class VersionPublic(BaseModel):
    space: str
    name: str = Field(description="v000, v001, ... in the order captures were stored.")
    index: int
    capture_name: str
    created: datetime
    n_objects: int
    up: list[float] | None = Field(
        None,
        description="Unit vector against gravity in world coordinates, estimated from the "
        "cameras and level surfaces (null for versions processed before it was recorded). "
        "GLB meshes carry the rotation taking it to +Y on their node; PLY meshes are rotated "
        "so that it is +Z.",
    )
    manifest: dict[str, Any] | None = Field(
        None, description="The version's manifest (only on GET of one version)."
    )


class VersionsPublic(BaseModel):
    data: list[VersionPublic]
    count: int


# -- jobs ---------------------------------------------------------------------------------------


class JobPublic(BaseModel):
    id: str
    kind: str = Field(description="process (an upload) or train.")
    space: str | None
    state: Literal["queued", "running", "done", "failed", "cancelled"]
    progress: float = Field(ge=0, le=1)
    stage: str = Field(description="What the job is doing: starting, fuse, scene, save, ...")
    error: str | None
    params: dict[str, Any]
    result: dict[str, Any] | None = Field(description="When done: e.g. {'version': 'v001'}.")
    created: datetime
    updated: datetime
    finished: bool


class JobsPublic(BaseModel):
    data: list[JobPublic]
    count: int


# -- objects and user actions -------------------------------------------------------------------


class ObjectPublic(BaseModel):
    """An object of a version, after the user's actions (other stored fields pass through)."""

    model_config = ConfigDict(extra="allow")

    key: str = Field(description="Stable id within the version, '<class>:<n>'.")
    class_name: str
    name: str | None = Field(description="The user's name for it, if any.")
    n_voxels: int
    centroid: list[float]
    bbox_min: list[float]
    bbox_max: list[float]
    remembered: bool = False
    merged_into: str | None = Field(None, description="Key of the object it is now part of.")
    members: list[str] = Field(description="Keys it is made of (itself first).")
    carried_from: dict[str, Any] | None = Field(
        None,
        description="Where its name and label came from: {version, key} of the object a diff "
        "found it to be (POST /diff/carry-over).",
    )


class ObjectsPublic(BaseModel):
    data: list[ObjectPublic]
    count: int


class RenameCreate(Strict):
    name: Name


class RememberCreate(Strict):
    label: Name | None = Field(
        None,
        description="Its identity in the in-situ model (default: the key); pass the identity "
        "an object was re-identified as to keep tracking it across versions.",
    )


class MergeCreate(Strict):
    keys: list[str] = Field(
        min_length=2,
        max_length=256,
        description="Objects of this version; the first one is kept, the others become its parts.",
    )
    name: Name | None = None


class UndoCreate(Strict):
    label_id: int = Field(
        ge=1,
        le=2**63 - 1,
        description="The action to undo: the label id in the response of the action (required, "
        "so that one client never undoes another's action).",
    )


class LabelPublic(BaseModel):
    id: int
    space: str
    version: str | None
    action: str
    payload: dict[str, Any]
    created: datetime
    undone: datetime | None


class LabelsPublic(BaseModel):
    data: list[LabelPublic]
    count: int


class ActionPublic(BaseModel):
    label: LabelPublic = Field(description="The stored action (undo it by its id).")
    object: ObjectPublic | None = Field(description="The object after the action.")


# -- search ---------------------------------------------------------------------------------------


class RankedObjectPublic(BaseModel):
    key: str
    label: str = Field(description="The user's name if any, else the key.")
    class_name: str
    score: float = Field(
        description="How far its vertices' similarity to the text stands above the scene's "
        "typical surface, in standard deviations (their mean, shrunk for small objects)."
    )
    relevance: float = Field(
        description="The same on the heat map's [0, 1] scale (1 = 3 standard deviations)."
    )
    name: str | None = Field(None, description="The user's personal name for the object.")
    by_name: bool = Field(
        False, description="First because the text says its personal name (not by features)."
    )


class SearchPublic(BaseModel):
    space: str
    version: str
    text: str
    negatives: list[str] = Field(description="Texts the query was contrasted with.")
    objects: list[RankedObjectPublic]
    vertex_count: int
    heat_low: float = Field(
        description="The heat map's colour ramp starts at this relevance (the query's 80th "
        "percentile, at least one standard deviation above the typical surface); below it "
        "the mesh is drawn grey."
    )
    heat_high: float = Field(
        description="Relevance drawn in the ramp's full colour (the query's 99.5th "
        "percentile, at most 1)."
    )


class LiveRankedObjectPublic(RankedObjectPublic):
    """A ranked object of a live scene, with where it is (to outline it, or fly to it)."""

    centroid: list[float]
    bbox_min: list[float]
    bbox_max: list[float]
    box: dict[str, Any] | None = Field(
        None, description="Its box upright on gravity: {center, size, axes}, when known."
    )


class LiveSearchPublic(BaseModel):
    space: str
    session: str
    fused: int = Field(description="Frames fused into the scene searched.")
    text: str
    negatives: list[str] = Field(description="Texts the query was contrasted with.")
    objects: list[LiveRankedObjectPublic]
    vertex_count: int = Field(description="Vertices of the live scene's mesh.")
    heat_low: float = Field(description="As a version's search: grey below this relevance.")
    heat_high: float = Field(description="Relevance drawn in the ramp's full colour.")


class LiveHeatChunkPublic(BaseModel):
    key: list[int] = Field(description="The chunk of `.../live/mesh` these values are for.")
    revision: int = Field(
        description="The chunk's revision they are for: apply them to that revision only "
        "(its vertex order)."
    )
    n_vertices: int
    relevance: str = Field(
        description="Base64 little-endian float16, one value in [0, 1] per chunk vertex."
    )
    colors: str = Field(description="Base64 uint8 r, g, b per chunk vertex: the heat colours.")


class LiveHeatPublic(LiveSearchPublic):
    seq: int = Field(description="The mesh sequence number the chunks are from.")
    chunks: list[LiveHeatChunkPublic]


# -- learning and diff ---------------------------------------------------------------------------


class TrainCreate(Strict):
    versions: list[str] | None = Field(
        None,
        max_length=1000,
        description="Versions whose labels to learn from (default: all with remembered objects).",
    )
    max_epochs: int | None = Field(None, ge=1, le=1000, description="Default: 200.")
    time_budget_s: float | None = Field(
        None, gt=0, le=3600, description="Stop training after this long (default: 120 s)."
    )


class ModelClassPublic(BaseModel):
    model_config = ConfigDict(extra="allow")

    index: int = Field(description="Output index (0, the null class, is not listed).")
    label: str = Field(description="Identity across versions (the key where first remembered).")
    name: str | None = Field(description="The user's name for it, if any.")
    key: str | None = Field(description="Its key in the version it was last trained from.")
    class_name: str | None
    version: str | None = Field(description="That version.")
    active: bool = Field(description="False once forgotten.")


class ModelPublic(BaseModel):
    """The in-situ model of a space; ``trained: false`` (and nothing else) when there is none
    yet."""

    model_config = ConfigDict(extra="allow")

    space: str
    trained: bool
    trained_at: str | None = Field(None, description="When it was saved (UTC, ISO 8601).")
    versions: list[str] = Field([], description="Versions it was trained from (last training).")
    encoder: str | None = None
    fine_tuned: bool | None = Field(None, description="Whether it extended a previous model.")
    epochs: int | None = None
    accuracy: float | None = Field(None, description="Training accuracy of the last epoch.")
    stopped: str | None = Field(None, description="accuracy, epochs or time.")
    classes: list[ModelClassPublic] = []
    n_classes: int = Field(0, description="Active remembered classes.")


class DiffObjectPublic(BaseModel):
    """What happened to one object remembered on the base version."""

    model_config = ConfigDict(extra="allow")

    key: str = Field(description="Its key in the base version.")
    label: str
    name: str | None
    class_name: str
    state: Literal["unchanged", "moved", "missing", "untrained"] = Field(
        description="untrained: remembered after the model was trained (learn again)."
    )
    matched: str | None = Field(description="Its key in the later version (None if missing).")
    parts: list[str] = Field(description="Further keys of the later version that are part of it.")
    displacement_m: list[float] | None = Field(description="Motion of its centroid (base frame).")
    distance_m: float
    rotation_deg: float
    surface_distance_m: float | None
    centroid_old: list[float] | None
    centroid_new: list[float] | None
    motion: list[list[float]] | None = Field(description="(4, 4) rigid motion, base frame.")
    identification: dict[str, Any] | None
    evidence: dict[str, float] | None = Field(
        None, description="Scaled distances of the match: model, feature, color, shape, combined."
    )
    in_place: bool = Field(False, description="Found where it was (in the base's frame).")


class DiffNewPublic(BaseModel):
    model_config = ConfigDict(extra="allow")

    key: str = Field(description="Its key in the later version.")
    class_name: str
    n_voxels: int
    centroid_m: list[float]
    resembles: str | None = Field(description="Look-alikes: the label it is taken for.")
    parts: list[str] = Field([], description="Adjacent keys reported with it as one object.")
    identification: dict[str, Any] | None


class CarryOverPublic(BaseModel):
    """The labels a carry-over logged on the later version."""

    space: str
    base: str
    version: str
    added: list[LabelPublic] = Field(
        description="In the order they apply (merge, remember, rename)."
    )


class DiffPublic(BaseModel):
    """:meth:`insitu.learn.diff.Diff.to_dict` with the space, versions and model."""

    model_config = ConfigDict(extra="allow")

    space: str
    base: str
    version: str
    model: dict[str, Any] = Field(description="trained_at, versions of the model used.")
    counts: dict[str, int] = Field(description="unchanged, moved, missing, new.")
    move_threshold_m: float
    registration: dict[str, Any] = Field(description="Later version -> base (T_old_new, ...).")
    objects: list[DiffObjectPublic] = Field(description="The objects remembered on base.")
    new: list[DiffNewPublic] = Field(description="Objects the model does not know.")
    lookalikes: list[DiffNewPublic] = Field(
        description="Second objects taken for a remembered one that was found elsewhere."
    )


# -- service ---------------------------------------------------------------------------------------


class HealthPublic(BaseModel):
    status: Literal["ok"]


class InfoPublic(BaseModel):
    insitu: str
    api: str
    python: str
    torch: str
    encoder: str
    device: str
    jobs_running: int
