"""insitu.scene.colors: the palette and the class / object colourings of a stored scene."""

from __future__ import annotations

import numpy as np
import pytest

from insitu.errors import ConfigError
from insitu.scene.colors import NONE_RGB, class_colors, object_colors, palette, vertex_colors
from insitu.spaces import open_scene
from insitu.store import Store


def test_palette_is_repeatable_and_distinct():
    a = palette(np.arange(40))
    assert a.dtype == np.uint8 and a.shape == (40, 3)
    np.testing.assert_array_equal(a, palette(np.arange(40)))
    assert len({tuple(c) for c in a}) == 40
    np.testing.assert_array_equal(palette(np.array([5])), a[5:6])


@pytest.fixture(scope="module")
def scene(seeded):
    with Store(seeded) as store:
        return open_scene(store, "home", "v000")[1]


def test_class_and_object_colourings(scene):
    cls = class_colors(scene)
    assert cls.shape == (scene.mesh.n_vertices, 3)
    vc = np.asarray(scene.vertex_class)
    for c in np.unique(vc):
        rows = cls[vc == c]
        assert (rows == rows[0]).all()  # one colour per class
        if c < 0:
            assert tuple(rows[0]) == NONE_RGB
    obj = object_colors(scene)
    vo = np.asarray(scene.vertex_object)
    ids = [o.object_id for o in scene.objects if (vo == o.object_id).any()]
    a, b = ids[-2], ids[-1]
    merged = object_colors(scene, merged={b: a})
    np.testing.assert_array_equal(merged[vo == b][0], obj[vo == a][0])
    assert not np.array_equal(obj[vo == b][0], obj[vo == a][0])
    np.testing.assert_array_equal(vertex_colors(scene, "rgb"), scene.mesh.colors)
    with pytest.raises(ConfigError, match="unknown colouring"):
        vertex_colors(scene, "rainbow")
