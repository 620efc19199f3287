"""The bridge encoder: a real, if closed-set, zero-shot vision-language space."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from insitu.errors import ConfigError
from insitu.models.bridge import BridgeConfig, cell_centres, imagenet_categories

skdata = pytest.importorskip("skimage.data")

TEXTS = ["a cat", "a cup of coffee", "a rocket", "an astronaut"]


def mean_feature(encoder, rgb: np.ndarray) -> torch.Tensor:
    fm = encoder.encode_image_dense(rgb)
    return F.normalize(fm.features.reshape(-1, fm.dim).mean(0), dim=0)


class TestZeroShot:
    @pytest.mark.parametrize(
        ("photo", "text"), [("chelsea", "a cat"), ("coffee", "a cup of coffee")]
    )
    def test_photo_matches_its_text(self, lite0, photo, text):
        sims = torch.as_tensor(lite0.encode_text(TEXTS)) @ mean_feature(
            lite0, getattr(skdata, photo)()
        )
        assert TEXTS[int(sims.argmax())] == text, dict(zip(TEXTS, sims.tolist(), strict=True))

    def test_coffee_query_ranks_coffee_photo_first(self, lite0):
        photos = [skdata.chelsea(), skdata.coffee(), skdata.rocket(), skdata.astronaut()]
        feats = torch.stack([mean_feature(lite0, p) for p in photos])
        query = torch.as_tensor(lite0.encode_text(["a cup of coffee"]))[0]
        assert int((feats @ query).argmax()) == 1

    def test_whole_crops_match_their_text(self, lite0):
        """Object-centred crops are classified whole: each photo's crop finds its caption."""
        photos = [skdata.chelsea(), skdata.coffee(), skdata.rocket(), skdata.astronaut()]
        crops = [
            p[p.shape[0] // 8 : -p.shape[0] // 8, p.shape[1] // 8 : -p.shape[1] // 8]
            for p in photos
        ]
        emb = lite0.encode_images(crops)
        assert emb.shape == (4, 384)
        torch.testing.assert_close(emb.norm(dim=1), torch.ones(4))
        text = torch.as_tensor(lite0.encode_text(TEXTS))
        assert int((emb[1] @ text.T).argmax()) == 1  # the coffee crop: "a cup of coffee"
        assert int((emb @ text[1]).argmax()) == 1  # "a cup of coffee": the coffee crop

    def test_cat_cells_are_cat_classes(self, lite0):
        logits = lite0.class_logits_dense(skdata.chelsea()).features
        top = logits.mean((0, 1)).topk(3).indices.tolist()
        names = [imagenet_categories()[i] for i in top]
        assert any("cat" in n or n == "tabby" for n in names), names


class TestTextEmbedder:
    def test_matches_sentence_transformers_reference(self, lite0):
        # Values from sentence-transformers' all-MiniLM-L6-v2 (encode, normalize_embeddings).
        e = lite0.encode_text(["a cup of coffee", "espresso", "a rocket"])
        assert isinstance(e, np.ndarray) and e.dtype == np.float32
        ref = np.array([-0.033568, 0.06589, 0.02798, 0.115837])
        np.testing.assert_allclose(e[0, :4], ref, atol=1e-5)
        sims = e @ e.T
        assert sims[0, 1] == pytest.approx(0.463351, abs=1e-5)
        assert sims[0, 2] == pytest.approx(0.343725, abs=1e-5)

    def test_long_and_empty_texts(self, lite0):
        e = lite0.encode_text(["word " * 600, ""])
        assert e.shape == (2, 384) and np.isfinite(e).all()

    def test_texts_need_no_image_side(self):
        """A search embeds texts only: the classifier and the 1000 class embeddings (seconds
        on a CPU) load on the first image."""
        from insitu.models import load_encoder

        enc = load_encoder("bridge:lite0", device="cpu")
        enc.encode_text(["a cup of coffee"])
        assert not {"net", "class_embeddings"} & set(vars(enc))
        assert enc.encode_image_dense(skdata.coffee()).dim == 384
        assert enc.class_embeddings.shape == (1000, 384)


class TestCellCentres:
    def test_matches_gradient_support(self):
        """The analytic centres equal the centre of each cell's receptive field, measured."""
        from efficientnet_lite_pytorch.utils import Conv2dDynamicSamePadding

        convs = [
            Conv2dDynamicSamePadding(1, 1, k, stride=s, bias=False)
            for k, s in [(3, 2), (5, 2), (3, 1), (5, 2)]
        ]
        for c in convs:
            torch.nn.init.constant_(c.weight, 1.0)
        net = torch.nn.Sequential(*convs)
        x = torch.zeros(1, 1, 1, 128, requires_grad=True)
        # rows: 1 px; columns: 128 px -> 16 cells; receptive field 35 px
        out = net(x)
        centres = cell_centres(convs, 128, axis=1)
        assert out.shape[-1] == len(centres) == 16
        for j in range(2, 13):  # cells whose 35 px receptive field the border does not clip
            (g,) = torch.autograd.grad(out[0, 0, 0, j], x, retain_graph=True)
            support = g[0, 0, 0].nonzero().flatten().float()
            assert float(support.min() + support.max()) / 2 == pytest.approx(float(centres[j]))


class TestConfig:
    @pytest.mark.parametrize(
        "kwargs",
        [
            {"variant": "lite9"},
            {"mode": "sparse"},
            {"temperature": 0},
            {"top_k": -1},
            {"context_subtraction": 2},
            {"class_template": "no braces"},
        ],
    )
    def test_rejects(self, kwargs):
        with pytest.raises(ConfigError):
            BridgeConfig(**kwargs)

    def test_cache_key_names_the_options(self, lite0):
        assert lite0.name == "bridge:lite0"
        assert lite0.cache_key.startswith("bridge:lite0?") and "mode=dense" in lite0.cache_key


def test_class_embeddings_are_kept_in_the_cache(tmp_path, monkeypatch):
    """A new process reads the 1000 class-name embeddings instead of embedding them again;
    an unreadable file is embedded again."""
    from insitu.models.bridge import BridgeEncoder

    monkeypatch.setenv("INSITU_CACHE", str(tmp_path))
    first = BridgeEncoder(BridgeConfig(variant="lite0"), device="cpu")
    made = first.class_embeddings
    (path,) = (tmp_path / "bridge-classes").glob("*.npy")
    second = BridgeEncoder(BridgeConfig(variant="lite0"), device="cpu")
    second.text.encode = None  # reading the file must not embed anything
    assert torch.equal(second.class_embeddings, made)
    path.write_bytes(b"not an array")
    third = BridgeEncoder(BridgeConfig(variant="lite0"), device="cpu")
    assert torch.allclose(third.class_embeddings, made, atol=1e-6)
    other = BridgeEncoder(BridgeConfig(variant="lite0", class_template="a {} here"), device="cpu")
    assert other._class_embeddings_path() != path


def test_fusing_hands_the_text_model_back_and_searches_still_embed(lite0):
    """Processing embeds its class names, then fuses for minutes without a text: the
    bridge's text model gives its pages back for the fusion (45-70 MB), and the next text is
    embedded as before."""
    from insitu.capture.frame import Frame
    from insitu.fusion import FusionConfig
    from insitu.models.segment import ZeroShotSegmenter
    from insitu.models.vocabulary import Vocabulary
    from insitu.pipeline import fuse_semantic, semantic_volume

    before = lite0.encode_text(["a cup of coffee"])
    segmenter = ZeroShotSegmenter(lite0, Vocabulary(("cup", "table"), (False, False)))
    assert "model" in vars(lite0.text)  # the class names were embedded by the model
    K = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])
    frame = Frame(
        rgb=skdata.coffee()[:240:5, :320:5].copy(), depth=np.full((48, 64), 1.0, np.float32),
        K_depth=K, K_color=K, T_world_cam=np.eye(4), timestamp=0.0, index=0,
    )  # fmt: skip
    released = []
    real = lite0.text.release_weights
    lite0.text.release_weights = lambda: released.append(real()) or released[-1]
    try:
        volume = semantic_volume(FusionConfig(voxel_size_m=0.05), lite0, segmenter)
        fuse_semantic([frame], volume, lite0, segmenter, progress=False)
    finally:
        del lite0.text.release_weights
    assert released and released[0] is True and volume.n_blocks > 0
    np.testing.assert_array_equal(lite0.encode_text(["a cup of coffee"]), before)
