"""The live mesh in chunks: the union of its chunks is the full mesh, and a frame remeshes
only the chunks it reached."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from insitu.capture import open_capture
from insitu.fusion import FusionConfig, Volume
from insitu.live.mesh import LiveMesh
from insitu.scene.mesh import extract_mesh


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    from insitu.synth import make_room, write_capture

    folder = write_capture(
        make_room(3, n_objects=4),
        tmp_path_factory.mktemp("room") / "cap",
        n_frames=8,
        width=120,
        height=90,
        seed=3,
    )
    return list(open_capture(folder))


def _faces(mesh) -> np.ndarray:
    """Faces as sorted rows of their vertices' rounded coordinates (order-free)."""
    tri = np.round(mesh.vertices[mesh.faces].astype(np.float64), 4)
    tri = np.sort(tri.reshape(len(tri), 9).reshape(len(tri), 3, 3), axis=1).reshape(len(tri), 9)
    return tri[np.lexsort(tri.T[::-1])]


def test_chunks_together_are_the_full_mesh(frames):
    vol = Volume(FusionConfig(voxel_size_m=0.05))
    live = LiveMesh(vol, threading.RLock(), chunk_blocks=2)
    for f in frames:
        vol.integrate(f)
    assert live.update() == 1
    full = extract_mesh(vol)
    parts = [c.mesh for c in live.since(0)]
    assert len(parts) > 4 and sum(m.n_faces for m in parts) == full.n_faces
    from insitu.scene.mesh import Mesh

    union = Mesh(
        np.concatenate([m.vertices for m in parts]),
        np.concatenate(
            [
                m.faces + off
                for m, off in zip(
                    parts, np.cumsum([0] + [m.n_vertices for m in parts[:-1]]), strict=True
                )
            ]
        ),
        np.concatenate([m.colors for m in parts]),
    )
    np.testing.assert_allclose(_faces(union), _faces(full), atol=1e-3)


def test_a_frame_remeshes_only_the_chunks_it_reaches(frames):
    vol = Volume(FusionConfig(voxel_size_m=0.05))
    live = LiveMesh(vol, threading.RLock(), chunk_blocks=2)
    for f in frames[:-1]:
        vol.integrate(f)
    first = live.update()
    assert live.since(first) == [] and live.update() == first  # nothing changed: no new seq
    near = frames[-1]
    vol.integrate(near)
    second = live.update()
    changed = {c.key for c in live.since(first)}
    assert second == first + 1 and 0 < len(changed) <= len(live.chunks)
    assert all(c.revision == first for c in live.chunks.values() if c.key not in changed)
