"""From the fused volume to a scene: mesh, per-vertex attributes, objects, inventory."""

from insitu.scene.mesh import Mesh, extract_mesh

__all__ = ["Mesh", "extract_mesh"]
