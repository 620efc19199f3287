"""Painting chosen objects over a faded mesh (what the diff view draws)."""

from __future__ import annotations

import numpy as np

from insitu.scene.colors import FADE_RGB, paint_objects


def test_painted_objects_in_their_colour_the_rest_faded(oracle_scene):
    scene = oracle_scene["scene"]
    things = [o for o in scene.objects if not o.stuff][:2]
    paint = {things[0].object_id: (255, 0, 0), things[1].object_id: (0, 0, 255)}
    out = paint_objects(scene, paint, fade=0.5)
    vo = np.asarray(scene.vertex_object)
    assert out.dtype == np.uint8 and out.shape == (scene.mesh.n_vertices, 3)
    for object_id, rgb in paint.items():
        assert (vo == object_id).any()
        assert (out[vo == object_id] == rgb).all()
    rest = ~np.isin(vo, list(paint))
    base = np.asarray(scene.mesh.colors, dtype=np.float64)[rest]
    assert np.abs(out[rest] - (0.5 * base + 0.5 * FADE_RGB)).max() <= 1.0
    # Without fading the rest keeps its fused colour.
    assert (paint_objects(scene, {}, fade=0.0) == np.asarray(scene.mesh.colors)).all()
