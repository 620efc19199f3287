"""The graph model's geometric inputs: normals and offsets as node attributes, the first
EdgeConv graph from 3D neighbours, graphs that cover the object, and the evidence that
re-identification weighs beside the model."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from insitu.learn.core import NodeSpec
from insitu.learn.data import GraphPool, GraphSampler, farthest_points, node_attributes
from insitu.learn.evidence import describe, gather_evidence, merged_shape
from insitu.learn.model import GraphClassifier, ModelConfig
from insitu.scene.geometry import vertex_normals, voxel_normals


def test_node_attributes_carry_unit_normals_and_centred_offsets(days):
    scene = days["taught"]
    obj = max((o for o in scene.objects if not o.stuff), key=lambda o: o.n_voxels)
    rows = np.flatnonzero(np.asarray(scene.voxel_object) == obj.object_id)
    nodes = NodeSpec(scene.feature_dim, use_color=True, use_offset=True, use_normal=True)
    a = node_attributes(scene, rows, nodes).astype(np.float32)
    assert a.shape == (len(rows), scene.feature_dim + 9)
    normals, offsets = a[:, nodes.geometry_slice][:, :3], a[:, nodes.offset_slice]
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=2e-3)
    np.testing.assert_allclose(offsets.mean(0), 0.0, atol=2e-3)
    # a floor's normals agree with each other: one orientation per surface
    floor = next(o for o in scene.objects if o.class_name == "floor")
    n = voxel_normals(scene)[np.asarray(scene.voxel_object) == floor.object_id]
    assert np.abs(n.mean(0)).max() > 0.9
    # looked up for some voxels only (what a diff's graphs need), the same normals
    np.testing.assert_array_equal(voxel_normals(scene, rows), voxel_normals(scene)[rows])
    assert voxel_normals(scene, rows[:0]).shape == (0, 3)
    assert NodeSpec.from_dict({"feature_dim": 8, "use_color": 1, "use_offset": 0}).in_dim == 11


def test_vertex_normals_point_out_of_a_sphere_and_weigh_faces_by_area():
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=3)
    n = vertex_normals(sphere.vertices, sphere.faces)
    radial = sphere.vertices / np.linalg.norm(sphere.vertices, axis=1, keepdims=True)
    assert (np.einsum("ij,ij->i", n, radial) > 0.999).all()
    # A vertex shared by a large face in the xy plane and a small one in the xz plane leans
    # towards the large face's normal; a vertex of no face gets zeros.
    v = np.array([[0, 0, 0], [2, 0, 0], [0, 2, 0], [0, 0, 0.1], [5, 5, 5]], float)
    f = np.array([[0, 1, 2], [0, 3, 1]])
    n = vertex_normals(v, f)
    expected = np.array([0.0, 0.1, 2.0]) / np.linalg.norm([0.0, 0.1, 2.0])
    np.testing.assert_allclose(n[0], expected, atol=1e-6)
    np.testing.assert_array_equal(n[4], 0.0)


def test_first_graph_is_the_3d_neighbourhood():
    """With spatial_graph a node's first EdgeConv output depends on its 3D neighbours only:
    changing the features of a node far away in space leaves it unchanged."""
    torch.manual_seed(0)
    cfg = ModelConfig(in_dim=7, n_classes=3, k=4, spatial_graph=True)
    net = GraphClassifier(cfg).eval()
    pos = torch.rand(1, 16, 3)
    x = torch.cat([torch.randn(1, 16, 4), pos], dim=2)
    far = int((pos[0] - pos[0, 0]).norm(dim=1).argmax())  # node 0's farthest node
    y = x.clone()
    y[0, far, :4] = x[0, 0, :4] + 1e-3  # a feature twin of node 0, far away in space
    outs = []
    net.edges[0].register_forward_hook(lambda m, i, o: outs.append(o))
    net.embed(x), net.embed(y)
    torch.testing.assert_close(outs[0][0, 0], outs[1][0, 0])
    legacy = {k: v for k, v in cfg.to_dict().items() if k != "spatial_graph"}
    assert ModelConfig.from_dict(legacy).spatial_graph is False  # models saved before


def test_graphs_cover_the_object():
    """Farthest-point draws reach the ends of a long object that uniform draws often miss."""
    gen = torch.Generator().manual_seed(0)
    line = torch.linspace(0, 1, 400)
    p = torch.stack([line, torch.zeros(400), torch.zeros(400)], 1)[None].repeat(64, 1, 1)
    pick = farthest_points(p, 30, gen)
    xs = torch.gather(p[..., 0], 1, pick)
    gaps_fps = xs.sort(1).values.diff(1).max(1).values
    uniform = p[0, torch.randint(400, (64, 30), generator=gen), 0].sort(1).values
    gaps_uni = uniform.diff(1).max(1).values
    assert gaps_fps.median() < 0.5 * gaps_uni.median()
    nodes = NodeSpec(2, use_offset=True)
    attrs = np.concatenate([np.zeros((400, 2)), p[0].numpy()], 1)
    pool = GraphPool.build([(attrs, 0, "line")])
    g = GraphSampler(pool, nodes, n_points=30, device="cpu", seed=0).draw(torch.zeros(8).long())
    assert g.shape == (8, 30, 5)
    assert float((g[..., 2].amax(1) - g[..., 2].amin(1)).min()) > 0.9  # end to end


def test_farthest_points_pick_as_the_textbook_greedy_rule_does():
    # Each pick the point farthest from those picked so far, distances from the coordinates.
    gen = torch.Generator().manual_seed(3)
    p = torch.rand(16, 120, 3, generator=gen)
    pick = farthest_points(p, 30, torch.Generator().manual_seed(5)).numpy()
    start = torch.randint(120, (16,), generator=torch.Generator().manual_seed(5)).numpy()
    pts = p.numpy().astype(np.float64)
    for b in range(16):
        chosen = [int(start[b])]
        dist = np.full(120, np.inf)
        for _ in range(29):
            dist = np.minimum(dist, ((pts[b] - pts[b, chosen[-1]]) ** 2).sum(1))
            chosen.append(int(dist.argmax()))
        assert pick[b].tolist() == chosen


def test_evidence_is_zero_for_the_same_object_and_about_one_between_objects(days):
    from insitu.learn.data import object_members

    scene = days["taught"]
    members = object_members(scene)
    things = [o.key for o in scene.objects if not o.stuff and o.n_voxels >= 30]
    shapes = describe(scene, members, things)
    model_d = np.where(np.eye(len(things), dtype=bool), 0.0, 1.0)
    ev = gather_evidence(shapes, shapes, shapes, model_d, 1.0)
    comb = ev.combined
    assert np.allclose(np.diag(comb), 0.0)
    off = comb[~np.eye(len(things), dtype=bool)]
    assert 0.5 < np.median(off) < 2.0
    # an object cut in two is closer to itself as the union of its pieces than by a half
    s = shapes[0]
    half = len(s.points) // 2
    a = dataclasses.replace(s, points=s.points[:half], key="a")
    b = dataclasses.replace(s, points=s.points[half:], key="b")
    whole = merged_shape([a, b], "a")
    np.testing.assert_allclose(whole.extents, s.extents, rtol=1e-6)
    ev2 = gather_evidence([s], [a, whole], shapes[1:], np.zeros((1, 2)), 1.0)
    assert ev2.combined[0, 1] <= ev2.combined[0, 0]
