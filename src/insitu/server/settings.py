"""Server settings: environment variables ``INSITU_*`` (and ``insitu serve`` flags) via
pydantic-settings. Every field below is one ``INSITU_<NAME>`` variable."""

from __future__ import annotations

import ipaddress
import json
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from insitu.defaults import DEFAULT_ENCODER
from insitu.store import resolve_data_dir

API_PREFIX = "/api/v1"
"""Every route but the docs page lives under this prefix."""
DEFAULT_PORT = 3291
"""The port of the paper's reference server, kept so AR clients find us where they looked."""
SERVER_DIR = ".server"
"""Hidden folder of the data directory for the server: ``token``, ``uploads/``, demo input."""

MiB = 1024 * 1024


class ServerSettings(BaseSettings):
    """How ``insitu serve`` runs. Defaults are safe: loopback only, auth on, CORS off."""

    model_config = SettingsConfigDict(env_prefix="INSITU_", extra="ignore")

    data: Path | None = None
    """Data directory (``INSITU_DATA``; default: the user data folder)."""
    host: str = "127.0.0.1"
    """Interface to bind. Anything but loopback is logged as a warning."""
    port: int = Field(DEFAULT_PORT, ge=0, le=65535)
    """TCP port."""
    token: str | None = None
    """The API bearer token. Unset: read from ``token_file``, generated there on first start."""
    token_file: Path | None = None
    """Where the token is kept (mode 0600); default ``<data>/.server/token``."""
    cors_origins: Annotated[list[str], NoDecode] = []
    """Origins allowed by CORS (comma-separated or a JSON list); empty = CORS off."""
    max_upload_bytes: int = Field(4096 * MiB, ge=1)
    """Largest capture archive accepted (HTTP 413 beyond)."""
    max_body_bytes: int = Field(1 * MiB, ge=1)
    """Largest request body on every other route."""
    max_extract_bytes: int = Field(16384 * MiB, ge=1)
    """Largest total size of an archive's extracted files."""
    max_extract_ratio: float = Field(200.0, gt=1)
    """Largest ratio of extracted size to archive size (zip bombs)."""
    max_members: int = Field(100_000, ge=1)
    """Most files and folders in one archive (its directory is held in memory: about 100
    MB at this limit would be too much, 100 000 costs some 40 MB)."""
    max_image_pixels: int = Field(2048 * 2048, ge=1)
    """Most pixels of one image of an upload, checked from its header before decoding
    (ARKit's 1920 x 1440, Kinect's 1920 x 1080 and 2048 x 1536 fit; checking a frame costs
    about 20 bytes per pixel at the peak, so raise it for 4K colour knowing that)."""
    max_capture_pixels: int = Field(20_000_000_000, ge=1)
    """Most pixels of all the images of one upload together (bounds the check's time)."""
    max_capture_frames: int = Field(50_000, ge=1)
    """Most frames of one upload (after stride and max_frames)."""
    workers: int = Field(1, ge=1, le=32)
    """Background jobs (processing, training) run at the same time."""
    encoder: str = DEFAULT_ENCODER
    """Encoder spec used to process uploads (``bridge``, ``openclip:MODEL/PRETRAINED``)."""
    device: str | None = None
    """Torch device for processing and search (default: CUDA when present)."""
    voxel_size_m: float = Field(0.04, gt=0.001, le=1.0)
    """Default voxel size of processing (an upload may ask for another)."""
    vocabulary_file: str | None = None
    """Class list file for processing (default: the 133 COCO-panoptic classes)."""
    cache_dir: str | None = None
    """Feature-map cache for processing (re-processing then skips encoding)."""
    backend: Literal["local", "ray"] = "local"
    """Where processing jobs fuse: ``local`` (the server's process) or ``ray`` (frames sharded
    over a Ray cluster; its workers load ``encoder`` themselves)."""
    ray_address: str | None = None
    """With ``backend=ray``: the cluster to use (default: a local one, started with the
    server and stopped with it)."""
    ray_workers: int | None = Field(None, ge=1)
    """With ``backend=ray``: encoder workers (default: one per GPU, else one per CPU)."""
    scene_cache: int = Field(4, ge=1, le=256)
    """Versions kept open for meshes and search (memory-mapped; search reads the maps' fp16
    vertex features in place)."""
    demo: bool = False
    """Create the space ``demo`` from a synthetic capture on start, if it does not exist."""
    demo_frames: int = Field(40, ge=2, le=2000)
    """Frames of each synthetic demo capture (``insitu demo``'s default)."""
    sse_interval_s: float = Field(0.25, gt=0, le=10)
    """How often the job event stream looks for progress."""
    live_queue_frames: int = Field(4, ge=1, le=1024)
    """Frames a live session holds waiting to be fused; one arriving at a full queue is
    dropped (and the device told)."""
    live_resume_s: float = Field(300.0, gt=0)
    """How long a live session waits for its device to reconnect before it is closed into
    a version."""

    @field_validator("cors_origins", mode="before")
    @classmethod
    def _split_origins(cls, value: object) -> object:
        if isinstance(value, str):
            if value.lstrip().startswith("["):
                return json.loads(value)
            return [v.strip() for v in value.split(",") if v.strip()]
        return value

    @field_validator("token")
    @classmethod
    def _check_token(cls, value: str | None) -> str | None:
        if value is not None and (len(value) < 16 or not value.isprintable() or " " in value):
            raise ValueError("the token must be at least 16 printable characters, no spaces")
        return value

    @property
    def data_dir(self) -> Path:
        return resolve_data_dir(self.data)

    @property
    def server_dir(self) -> Path:
        return self.data_dir / SERVER_DIR

    @property
    def token_path(self) -> Path:
        return self.token_file or self.server_dir / "token"


def bind_warning(host: str) -> str | None:
    """A warning when ``host`` is not a loopback address, else ``None``."""
    if host in ("localhost",):
        return None
    try:
        if ipaddress.ip_address(host).is_loopback:
            return None
    except ValueError:
        pass
    everyone = host in ("", "0.0.0.0", "::", "[::]")
    where = "ALL network interfaces" if everyone else f"{host!r}, not loopback"
    return (
        f"binding to {where}: anyone who can reach this machine can try the API "
        "(the bearer token is the only protection; traffic is not encrypted, use a TLS proxy)"
    )
