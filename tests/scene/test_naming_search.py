"""Object naming by pooled evidence and label-aware search, on the oracle room."""

from __future__ import annotations

import copy

import numpy as np
import torch

from insitu.evaluation.segmentation import voxel_instances
from insitu.query import QueryConfig, SceneSearch
from insitu.scene.appearance import name_objects


def _gt_class_of_objects(scene, room) -> dict[int, str]:
    inst = voxel_instances(scene, room)
    cls = {o.instance_id: o.class_name for o in room.objects}
    out = {}
    for o in scene.objects:
        if o.stuff:
            continue
        members = [cls.get(int(i), "") for i in inst[np.asarray(scene.voxel_object) == o.object_id]]
        out[o.object_id] = max(set(members), key=members.count)
    return out


def test_objects_are_named_by_their_pooled_feature_despite_a_hub_prompt(oracle_scene):
    scene = copy.deepcopy(oracle_scene["scene"])
    names = list(scene.vocabulary.names)
    text = oracle_scene["encoder"].encode_text([f"a photo of {n}" for n in names]).float()
    # A "hub": one thing class's prompt made the mean of every surface feature, so it is
    # closer than any other to most cells; calibration over the objects must divide it out.
    hub = next(i for i, o in enumerate(names) if not scene.vocabulary.stuff[i])
    mean = torch.from_numpy(np.asarray(scene.voxel_features, np.float32).mean(0))
    text[hub] = 0.2 * text[hub] + mean / mean.norm()
    text[hub] /= text[hub].norm()
    name_objects(scene, text, temperature=0.01)
    truth = _gt_class_of_objects(scene, oracle_scene["room"])
    named = {o.object_id: o.class_name for o in scene.objects if not o.stuff}
    right = [named[k] == truth[k] for k in named if truth[k]]
    assert len(right) >= 6 and np.mean(right) >= 0.8, (named, truth)
    assert sum(n == names[hub] for n in named.values()) <= 2
    # Vertices and voxels follow their objects' names.
    cls_of = {o.object_id: o.class_index for o in scene.objects}
    vo = np.asarray(scene.vertex_object)
    some = np.flatnonzero(vo > 0)[::50]
    assert all(scene.vertex_class[v] == cls_of[vo[v]] for v in some)


def test_misleading_views_do_not_rename_objects_by_default(oracle_scene):
    """Names come from the pooled surface feature; the object-centred views serve search
    unless ``evidence_weight`` asks them to vote (an ImageNet classifier's reading of a whole
    crop named a real room's objects worse than the fused features did)."""
    from insitu.scene.appearance import AppearanceConfig

    base = oracle_scene["scene"]
    names = list(base.vocabulary.names)
    text = oracle_scene["encoder"].encode_text([f"a photo of {n}" for n in names]).float()
    truth = _gt_class_of_objects(base, oracle_scene["room"])
    things = [o for o in base.objects if not o.stuff and truth[o.object_id]]
    # Each object's views look exactly like the next object's class.
    views = np.zeros((len(base.objects) + 1, text.shape[1]), np.float32)
    for o, nxt in zip(things, things[1:] + things[:1], strict=True):
        views[o.object_id] = text[names.index(truth[nxt.object_id])].numpy()

    def named(config, object_features) -> dict[int, str]:
        scene = copy.deepcopy(base)
        scene.object_features = object_features.astype(np.float16)
        name_objects(scene, text, temperature=0.05, config=config)  # the bridge's
        return {o.object_id: o.class_name for o in scene.objects}

    unseen = named(None, np.zeros_like(views))
    assert np.mean([unseen[o.object_id] == truth[o.object_id] for o in things]) >= 0.8
    assert named(None, views) == unseen
    voted = named(AppearanceConfig(evidence_weight=2.0), views)  # asked to, they vote
    assert np.mean([voted[o.object_id] == truth[o.object_id] for o in things]) < 0.5


def test_a_query_naming_a_class_finds_what_the_scene_labelled_so(oracle_scene):
    scene = oracle_scene["scene"]
    labels_only = SceneSearch(scene, oracle_scene["encoder"], QueryConfig(label_blend=1.0))
    vc = np.asarray(scene.vertex_class)
    for cls in sorted({o.class_name for o in scene.objects if not o.stuff}):
        res = labels_only(cls)
        k = int((vc == scene.vocabulary.index(cls)).sum())
        top = np.argsort(-np.nan_to_num(res.z, nan=-np.inf))[:k]
        assert np.mean(vc[top] == scene.vocabulary.index(cls)) >= 0.95, cls
    # The floor is found by its label too, though it is never ranked as an object.
    floor = labels_only("floor")
    on_floor = vc == scene.vocabulary.index("floor")
    assert np.nanmean(floor.z[on_floor]) > np.nanmean(floor.z[~on_floor]) + 1.0
    assert all(o.class_name != "floor" for o in floor.objects)


def test_stuff_objects_other_than_structure_are_ranked(oracle_scene):
    scene = copy.deepcopy(oracle_scene["scene"])
    thing = max((o for o in scene.objects if not o.stuff), key=lambda o: o.n_voxels)
    thing.stuff = True  # e.g. a segment named by a stuff class such as "rug"
    res = SceneSearch(scene, oracle_scene["encoder"])(thing.class_name)
    assert res.objects[0].key == thing.key
    structure = {"floor", "wall", "ceiling"}
    assert all(o.class_name not in structure for o in res.objects)
    with_structure = SceneSearch(scene, oracle_scene["encoder"], QueryConfig(include_stuff=True))
    assert any(o.class_name in structure for o in with_structure("wall").objects)


def test_a_rare_label_near_the_query_does_not_outrank_what_the_features_find(oracle_scene):
    # The object the query is about carries another name, and a scrap of another object
    # carries the query's: standardised over the vertices, a label so rare would stand out
    # without bound and rank the scrap first on its label alone.
    scene = copy.deepcopy(oracle_scene["scene"])
    things = sorted((o for o in scene.objects if not o.stuff), key=lambda o: -o.n_voxels)
    target, scrap = things[0], things[-1]
    other = next(o for o in things if o.class_index != target.class_index)
    query = target.class_name
    vo, vc = np.asarray(scene.vertex_object), np.asarray(scene.vertex_class).copy()
    vc[vo == target.object_id] = other.class_index
    vc[vo == scrap.object_id] = target.class_index
    scene.vertex_class = vc
    assert (vc == target.class_index).mean() < 0.01
    res = SceneSearch(scene, oracle_scene["encoder"])(query)
    assert res.objects[0].key == target.key, [o.key for o in res.objects[:3]]
    uncapped = SceneSearch(scene, oracle_scene["encoder"], QueryConfig(max_label_z=np.inf))
    assert uncapped(query).objects[0].key == scrap.key  # what the cap prevents


def test_a_scrap_needs_stronger_evidence_than_a_whole_object_to_rank_first(oracle_scene):
    scene = oracle_scene["scene"]
    things = sorted((o for o in scene.objects if not o.stuff), key=lambda o: -o.n_voxels)
    whole, scrap = things[0], things[-1]
    assert scrap.n_voxels * scene.voxel_size_m**2 < 0.05  # a few hundred square centimetres
    vo = np.asarray(scene.vertex_object)
    sim = np.zeros(len(vo), np.float32)
    sim[vo == whole.object_id], sim[vo == scrap.object_id] = 2.0, 3.0
    relevance = np.clip(sim / 3, 0, 1)
    search = SceneSearch(scene, oracle_scene["encoder"])
    assert search._rank(sim, relevance)[0].key == whole.key
    sim[vo == scrap.object_id] = 20.0  # far stronger evidence wins
    assert search._rank(sim, relevance)[0].key == scrap.key
    no_prior = SceneSearch(scene, oracle_scene["encoder"], QueryConfig(prior_area_m2=0))
    sim[vo == scrap.object_id] = 3.0
    assert no_prior._rank(sim, relevance)[0].key == scrap.key
