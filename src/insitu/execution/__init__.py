"""Where fusion runs: in this process (``local``) or sharded over a Ray cluster (``ray``).

Every backend turns a capture into one fused :class:`~insitu.fusion.Volume`; post-processing
(mesh, objects) then runs once on it, in the caller. Fusion stores running averages as
(weighted sum, weight) pairs, so volumes fused from disjoint shards of the frames add up to
the volume fused from all of them: that is what makes the Ray backend's reduction exact.
"""

from insitu.execution.base import FuseBackend, FusedCapture, ShardError, make_backend
from insitu.execution.local import LocalBackend
from insitu.execution.shards import Shard, ShardFuser, plan_shards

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
