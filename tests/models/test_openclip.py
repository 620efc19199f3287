"""OpenCLIP loading (through the real checkpoint path), tiled and dense modes, missing weights."""

from __future__ import annotations

import time

import pytest
import torch
import torch.nn.functional as F
from encoder_fakes import TINY_OPENCLIP, random_rgb

from insitu.errors import ConfigError
from insitu.models import WeightsNotFound, load_encoder
from insitu.models import openclip as oc


@pytest.fixture(scope="module")
def spec(tiny_openclip_ckpt) -> str:
    return f"openclip:insitu-tiny@{tiny_openclip_ckpt}"


@pytest.fixture(scope="module")
def dense(spec):
    return load_encoder(spec, device="cpu", options={"mode": "dense", "dense_long_side": "64"})


class TestSpec:
    def test_parse(self):
        s = oc.OpenClipSpec.parse("ViT-B-16/laion2b_s34b_b88k@/w/ckpt.bin")
        assert (s.model, s.pretrained, s.checkpoint) == (
            "ViT-B-16",
            "laion2b_s34b_b88k",
            "/w/ckpt.bin",
        )
        assert s.name == "openclip:ViT-B-16/laion2b_s34b_b88k"
        assert oc.OpenClipSpec.parse("ViT-B-16@/w/ckpt.bin").name == "openclip:ViT-B-16@ckpt.bin"

    @pytest.mark.parametrize("bad", ["", "ViT-B-16", "/tag"])
    def test_parse_rejects(self, bad):
        with pytest.raises(ConfigError):
            oc.OpenClipSpec.parse(bad)

    def test_unknown_model_and_tag(self, tmp_path):
        with pytest.raises(ConfigError, match="unknown model"):
            load_encoder("openclip:No-Such-Model/x")
        with pytest.raises(ConfigError, match="known tags"):
            load_encoder("openclip:ViT-B-16/no_such_tag")


class TestLoading:
    def test_checkpoint_round_trip(self, spec, tiny_openclip_ckpt):
        """Weights loaded through the spec equal the ones saved."""
        enc = load_encoder(spec, device="cpu")
        saved = torch.load(tiny_openclip_ckpt, weights_only=True)
        for key, value in enc.model.state_dict().items():
            assert torch.equal(value, saved[key]), key
        assert enc.dim == 32 and enc.name == "openclip:insitu-tiny@tiny.pt"
        assert enc.weights_files == (str(tiny_openclip_ckpt),)  # keys the feature cache
        assert enc.zero_shot_temperature == pytest.approx(1 / 14.2857, rel=1e-3)  # logit_scale init

    def test_checkpoint_folder(self, tiny_openclip_ckpt):
        enc = load_encoder(f"openclip:insitu-tiny@{tiny_openclip_ckpt.parent}", device="cpu")
        assert enc.dim == 32

    def test_wrong_architecture_is_a_clear_error(self, tiny_openclip_ckpt):
        wide = {**TINY_OPENCLIP, "vision_cfg": {**TINY_OPENCLIP["vision_cfg"], "width": 96}}
        oc.register_openclip_config("insitu-tiny-wide", wide)
        with pytest.raises(ConfigError, match="could not load"):
            load_encoder(f"openclip:insitu-tiny-wide@{tiny_openclip_ckpt}", device="cpu")

    def test_registered_configs_leave_no_folder_behind(self, tmp_path):
        """A process that registers architectures (every test session does) removes the
        folder it wrote them to when it exits."""
        import json
        import os
        import subprocess
        import sys

        code = (
            "import json, sys, open_clip\n"
            "from insitu.models.openclip import register_openclip_config\n"
            "register_openclip_config('insitu-left', json.loads(sys.argv[1]))\n"
            "assert 'insitu-left' in open_clip.list_models()\n"
        )
        env = {**os.environ, "TMPDIR": str(tmp_path)}
        subprocess.run([sys.executable, "-c", code, json.dumps(TINY_OPENCLIP)], env=env, check=True)
        assert list(tmp_path.iterdir()) == []

    def test_missing_checkpoint_file(self, tiny_openclip_ckpt, tmp_path):
        # The fixture registers the architecture (else the error is "unknown model", and
        # whether an earlier test on this worker registered it decided the outcome).
        with pytest.raises(WeightsNotFound, match="does not exist"):
            load_encoder(f"openclip:insitu-tiny@{tmp_path / 'nope.pt'}")

    def test_finds_weights_in_a_hub_cache(self, tmp_path, monkeypatch):
        """The Hugging Face hub cache layout that open_clip's download fills is found."""
        repo = tmp_path / "models--laion--CLIP-ViT-B-16-laion2B-s34B-b88K"
        snap = repo / "snapshots" / "abc123"
        snap.mkdir(parents=True)
        (repo / "refs").mkdir()
        (repo / "refs" / "main").write_text("abc123")
        (snap / "open_clip_model.safetensors").write_bytes(b"x")
        monkeypatch.setattr(oc, "hub_cache_dir", lambda: tmp_path)
        path, _ = oc.find_weights("ViT-B-16", "laion2b_s34b_b88k")
        assert path == str(snap / "open_clip_model.safetensors")


class TestMissingWeights:
    def test_one_clear_error_fast(self, tmp_path, monkeypatch):
        monkeypatch.setattr(oc, "hub_cache_dir", lambda: tmp_path / "hub")
        monkeypatch.setattr(oc, "clip_url_cache_dir", lambda: tmp_path / "clip")
        start = time.perf_counter()
        with pytest.raises(WeightsNotFound) as info:
            load_encoder("openclip:ViT-B-16/laion2b_s34b_b88k")
        assert time.perf_counter() - start < 10  # no network attempt
        msg = str(info.value)
        assert str(tmp_path / "hub" / "models--laion--CLIP-ViT-B-16-laion2B-s34B-b88K") in msg
        assert "HF_HUB_CACHE" in msg and "copy" in msg
        assert "create_model('ViT-B-16', pretrained='laion2b_s34b_b88k')" in msg
        assert "@/path/to/" in msg

    def test_url_hosted_tag_names_the_clip_cache(self, tmp_path, monkeypatch):
        monkeypatch.setattr(oc, "hub_cache_dir", lambda: tmp_path / "hub")
        monkeypatch.setattr(oc, "clip_url_cache_dir", lambda: tmp_path / "clip")
        with pytest.raises(WeightsNotFound, match="vit_b_32-quickgelu-laion400m_e32"):
            load_encoder("openclip:ViT-B-32-quickgelu/laion400m_e32")


class TestDense:
    def test_value_path_is_attention_over_one_token(self, dense):
        """With a single token, attention is the identity mix: out_proj(v) exactly."""
        block = dense.model.visual.transformer.resblocks[-1]
        x = torch.randn(2, 1, 64)
        y = block.ln_1(x)
        ref = block.attn(y, y, y, need_weights=False)[0]
        assert torch.allclose(oc._value_path(block, x), ref, atol=1e-5)

    def test_embedding_matches_open_clip_at_native_size(self, dense):
        """At the model's own input size (no interpolation) the token path equals open_clip's
        own forward up to the last block (checked through forward_intermediates)."""
        v = dense.model.visual
        x = torch.randn(1, 3, 32, 32)
        with torch.no_grad():
            inter = v.forward_intermediates(
                x, indices=[0], intermediates_only=True, output_fmt="NLC"
            )
            t = v._embeds(x)
            t = v.transformer.resblocks[0](t)
        assert torch.allclose(inter["image_intermediates"][0], t[:, 1:], atol=1e-5)
        assert (
            oc.interpolate_pos_embed(v.positional_embedding, v.grid_size, v.grid_size)
            is v.positional_embedding
        )

    def test_whole_images_use_the_image_tower(self, dense):
        """encode_images is open_clip's own encode_image at the model's input size."""
        img = random_rgb(40, 56)
        emb = dense.encode_images([img, random_rgb(32, 32)])
        assert emb.shape == (2, dense.dim)
        torch.testing.assert_close(emb.norm(dim=1), torch.ones(2))
        x = oc.resize(oc.to_tensor(img, torch.device("cpu")), dense.image_size)
        with torch.no_grad():
            ref = F.normalize(dense.model.encode_image(dense._prep(x)).float(), dim=-1)[0]
        torch.testing.assert_close(emb[0], ref, atol=1e-5, rtol=1e-5)

    def test_non_square_grid(self, dense):
        fm = dense.encode_image_dense(random_rgb(48, 64))
        assert fm.features.shape == (6, 8, 32)  # 64 px long side, 8 px patches
        assert torch.allclose(fm.x, 8 * torch.arange(8) + 3.5)
        assert torch.allclose(fm.y, 8 * torch.arange(6) + 3.5)

    def test_positions_scale_back_to_the_original_image(self, dense):
        fm = dense.encode_image_dense(random_rgb(480, 640))
        assert fm.features.shape[:2] == (6, 8)
        assert torch.allclose(fm.x, 80 * torch.arange(8) + 39.5)

    def test_dense_differs_from_tiled_but_shares_the_text_space(self, spec, dense):
        tiled = load_encoder(spec, device="cpu")
        assert tiled.name == dense.name and tiled.cache_key != dense.cache_key
        assert torch.allclose(tiled.encode_text(["a cat"]), dense.encode_text(["a cat"]))

    def test_cell_features_follow_local_content(self, dense):
        """A half-black / half-white image gives two distinct feature groups."""
        img = random_rgb(64, 64) * 0
        img[:, 32:] = 255
        f = F.normalize(dense.encode_image_dense(img).features, dim=-1)
        left, right = f[:, :2].reshape(-1, 32), f[:, -2:].reshape(-1, 32)
        assert (left @ left.T).min() > (left @ right.T).max()
