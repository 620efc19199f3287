"""Defaults that the command line prints in its help, importable without torch.

``insitu --help`` and argument errors must answer at once, so the CLI's parsers take their
defaults from here instead of from the stages that use them (which load torch, numba and
trimesh); those stages import the same names from here.
"""

DEFAULT_ENCODER = "bridge"
"""Encoder spec of ``insitu process``, ``batch`` and the server (offline, no download)."""
DEFAULT_SHARD_FRAMES = 32
"""Frames per shard on the Ray backend."""
DEMO_SEED = 7
"""Seed of the demo's synthetic room (``insitu demo`` and ``insitu serve --demo`` agree)."""
DEFAULT_TEMPLATE = "a photo of {}"
"""Prompt template of class probabilities and search (one policy for both)."""
