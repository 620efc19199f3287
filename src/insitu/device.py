"""Device choice shared by every stage: CUDA when present, else CPU, overridable."""

from __future__ import annotations

import torch

from insitu.errors import ConfigError
from insitu.memory import release_gpu_library_code


def resolve_device(device: str | torch.device | None = None) -> torch.device:
    """Return the device to compute on.

    Args:
        device: ``None`` or ``"auto"`` picks CUDA when available, else CPU. Anything else is
            passed to :class:`torch.device` (``"cpu"``, ``"cuda"``, ``"cuda:1"``).

    Raises:
        ConfigError: the device string is invalid or names CUDA on a machine without it.
    """
    if not torch.cuda.is_available():
        # Nothing in this process can run the GPU libraries torch mapped at import: their
        # resident code (190 MB with the pinned CUDA build) goes back.
        release_gpu_library_code()
    if device is None or (isinstance(device, str) and device == "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise ConfigError(f"invalid device {device!r}: {exc}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device {device!r} requested but CUDA is not available here")
    return dev
