"""Vocabularies and zero-shot per-cell class probabilities."""

from __future__ import annotations

import pytest
import torch
from encoder_fakes import FakeEncoder, random_rgb

from insitu.errors import ConfigError, NotFound, ShapeError
from insitu.models import FeatureMap, Segmenter, Vocabulary, ZeroShotSegmenter, coco_panoptic
from insitu.models.segment import load_segmenter, register_segmenter


class TestVocabulary:
    def test_coco_panoptic(self):
        v = coco_panoptic()
        assert len(v) == 133 and len(v.things) == 90 and len(v.stuff_names) == 43
        assert {"table", "cabinet", "shelf", "counter", "door"} <= set(v.things)
        assert v.names[0] == "person" and "dining table" in v.things
        assert {"wall", "floor", "ceiling"} <= set(v.stuff_names)
        assert not any("merged" in n or "-" in n for n in v.stuff_names)

    def test_parse_and_round_trip(self):
        v = Vocabulary.parse("# mine\nchair\n\nwall [stuff]  # background\ncoffee machine\n")
        assert v.names == ("chair", "wall", "coffee machine") and v.stuff == (False, True, False)
        assert Vocabulary.parse(v.to_text()) == v
        assert v.index("wall") == 1
        with pytest.raises(NotFound):
            v.index("sofa")

    @pytest.mark.parametrize(
        "text", ["", "# only a comment\n", "chair\nchair\n", "a [b]\n", "cup/mug\n"]
    )
    def test_parse_rejects(self, text):
        with pytest.raises(ConfigError):
            Vocabulary.parse(text)

    def test_from_file(self, tmp_path):
        path = tmp_path / "v.txt"
        path.write_text("sofa\nfloor [stuff]\n")
        assert Vocabulary.from_file(path).stuff_names == ("floor",)
        with pytest.raises(NotFound):
            Vocabulary.from_file(tmp_path / "missing.txt")

    def test_extend(self):
        v = coco_panoptic().extend(["coffee machine", "chair", "coffee machine", " "])
        assert len(v) == 134 and v.names[-1] == "coffee machine"


class TestZeroShot:
    def test_probabilities_on_the_encoders_grid(self):
        enc = FakeEncoder()
        seg = ZeroShotSegmenter(enc, Vocabulary.from_names(["a", "b", "c"]))
        assert isinstance(seg, Segmenter)
        rgb = random_rgb(48, 64)
        feats = enc.encode_image_dense(rgb)
        probs = seg.segment(rgb, feats)
        assert probs.features.shape == (6, 8, 3)
        assert torch.allclose(probs.features.sum(-1), torch.ones(6, 8), atol=1e-5)
        assert torch.equal(probs.x, feats.x) and torch.equal(probs.y, feats.y)
        assert torch.equal(seg.segment(rgb).features, probs.features)  # encodes when not given

    def test_argmax_is_the_most_similar_prompt(self):
        enc = FakeEncoder()
        vocab = Vocabulary.from_names(["red", "green", "blue"])
        seg = ZeroShotSegmenter(enc, vocab, temperature=0.05)
        t = seg.text_embeddings
        fm = FeatureMap.regular(t[[2, 0, 1]].reshape(1, 3, -1), (8, 24))
        assert seg.probabilities(fm).features.argmax(-1).tolist() == [[2, 0, 1]]

    def test_temperature_from_encoder(self):
        enc = FakeEncoder()
        enc.zero_shot_temperature = 0.3
        assert ZeroShotSegmenter(enc, Vocabulary.from_names(["x"])).temperature == 0.3

    def test_rejects_foreign_features(self):
        seg = ZeroShotSegmenter(FakeEncoder(), Vocabulary.from_names(["x", "y"]))
        with pytest.raises(ShapeError):
            seg.probabilities(FeatureMap.regular(torch.ones(2, 2, 7), (4, 4)))

    def test_default_vocabulary_with_the_bridge(self, lite0):
        seg = ZeroShotSegmenter(lite0)
        assert len(seg.vocabulary) == 133 and seg.temperature == lite0.zero_shot_temperature
        probs = seg.segment(random_rgb(64, 96))
        assert probs.features.shape[-1] == 133

    def test_registry_seam(self):
        enc = FakeEncoder()
        assert isinstance(load_segmenter("zeroshot", encoder=enc), ZeroShotSegmenter)
        register_segmenter(
            "mine", lambda *, encoder, vocabulary=None: ZeroShotSegmenter(encoder, vocabulary)
        )
        assert load_segmenter("mine", encoder=enc).name == "zeroshot[fake]"
        with pytest.raises(ConfigError):
            load_segmenter("nope", encoder=enc)
