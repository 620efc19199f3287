"""Where fusion runs: in this process (``local``) or sharded over a Ray cluster (``ray``).

Every backend turns a capture into one fused :class:`~insitu.fusion.Volume`; post-processing
(mesh, objects) then runs once on it, in the caller. Fusion stores running averages as
(weighted sum, weight) pairs, so volumes fused from disjoint shards of the frames add up to
the volume fused from all of them: that is what makes the Ray backend's reduction exact.
"""

from insitu.errors import ConfigError
from insitu.execution.base import BACKENDS, FuseBackend, FusedCapture, ShardError
from insitu.execution.local import LocalBackend
from insitu.execution.shards import Shard, ShardFuser, plan_shards


def make_backend(name: str = "local", *, address: str | None = None, **ray_options):
    """``local`` or ``ray`` (``address``: an existing cluster; None starts a local one)."""
    if name == "local":
        if address is not None:
            raise ConfigError("--address needs --backend ray")
        return LocalBackend()
    if name == "ray":
        from insitu.execution.ray_backend import RayBackend

        return RayBackend(address, **ray_options)
    raise ConfigError(f"backend must be one of {', '.join(BACKENDS)}, got {name!r}")


__all__ = [
    "FuseBackend",
    "FusedCapture",
    "LocalBackend",
    "Shard",
    "ShardError",
    "ShardFuser",
    "make_backend",
    "plan_shards",
]
