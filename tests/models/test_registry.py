"""Encoder specs, the registration hook and option parsing."""

from __future__ import annotations

import numpy as np
import pytest
from encoder_fakes import FakeEncoder

from insitu.errors import ConfigError
from insitu.models import (
    CachedEncoder,
    list_encoders,
    load_encoder,
    load_text_encoder,
    register_encoder,
    unregister_encoder,
)
from insitu.models.bridge import BridgeConfig
from insitu.models.openclip import OpenClipConfig
from insitu.models.registry import config_from_options, has_text_side


@pytest.fixture
def registered():
    seen = []

    def factory(arg, *, device=None, options=None):
        seen.append((arg, device, options))
        return FakeEncoder(f"toy:{arg}" if arg else "toy")

    register_encoder("toy", factory)
    yield seen
    unregister_encoder("toy")


def test_register_and_load(registered):
    enc = load_encoder("toy:abc", device="cpu", options={"k": "v"})
    assert enc.name == "toy:abc"
    assert registered == [("abc", "cpu", {"k": "v"})]
    assert load_encoder("toy").name == "toy"


def test_cache_dir_wraps(registered, tmp_path):
    enc = load_encoder("toy", cache_dir=tmp_path)
    assert isinstance(enc, CachedEncoder) and enc.name == "toy"


def test_a_search_loads_the_text_side_where_one_is_registered(registered):
    """``load_text_encoder`` builds a registered text side alone; an encoder without one
    loads whole; the bridge's text side has the whole encoder's name, key and texts."""
    assert isinstance(load_text_encoder("toy:abc"), FakeEncoder) and registered[-1][0] == "abc"
    assert not has_text_side("toy:abc") and not has_text_side("no-such-encoder")
    texts = []

    class TextSide:
        name, dim = "toy", 16

        def encode_text(self, t):
            texts.append(t)
            return np.zeros((len(t), 16), np.float32)

    register_encoder(
        "toy", lambda *a, **k: FakeEncoder("toy"), text_factory=lambda *a, **k: TextSide()
    )
    side = load_text_encoder("toy")
    assert isinstance(side, TextSide) and side.encode_text(["a"]).shape == (1, 16)
    assert has_text_side("toy") and has_text_side("bridge:lite0")

    from insitu.models.bridge_text import BridgeText

    text = load_text_encoder("bridge:lite0", options={"top_k": "5"})
    assert isinstance(text, BridgeText) and text.config.top_k == 5
    whole = load_encoder("bridge:lite0", device="cpu", options={"top_k": "5"})
    assert (text.name, text.cache_key, text.weights_files) == (
        whole.name, whole.cache_key, whole.weights_files
    )  # fmt: skip
    np.testing.assert_array_equal(text.encode_text(["a mug"]), whole.encode_text(["a mug"]))


def test_unknown_prefix_lists_known():
    with pytest.raises(ConfigError, match="bridge"):
        load_encoder("nope:x")


@pytest.mark.parametrize("prefix", ["", "a b", "x:y"])
def test_bad_prefix(prefix):
    with pytest.raises(ConfigError):
        register_encoder(prefix, lambda *a, **k: None)


def test_list_encoders_reports_bridge_weights():
    infos = {i.spec: i for i in list_encoders()}
    assert infos["bridge"].weights_present and infos["bridge:lite0"].weights_present
    assert any(loc.endswith(".pth") for loc in infos["bridge"].locations)
    assert "openclip:ViT-B-16/laion2b_s34b_b88k" in infos


class TestOptions:
    def test_strings_are_converted(self):
        c = config_from_options(
            OpenClipConfig,
            {"mode": "dense", "tile-px": "224", "tiled_image_wh": "640x480", "batch_size": 4},
            where="t",
        )
        assert c == OpenClipConfig(
            mode="dense", tile_px=224, tiled_image_wh=(640, 480), batch_size=4
        )
        b = config_from_options(BridgeConfig, {"temperature": "0.5", "top_k": "3"}, where="t")
        assert b.temperature == 0.5 and b.top_k == 3

    @pytest.mark.parametrize(
        "opts", [{"nope": "1"}, {"tile_px": "big"}, {"tiled_image_wh": "1,2,3"}, {"mode": "x"}]
    )
    def test_rejects(self, opts):
        with pytest.raises(ConfigError):
            config_from_options(OpenClipConfig, opts, where="t")

    def test_bridge_variant_from_spec(self, lite0):
        assert lite0.config.variant == "lite0"
        with pytest.raises(ConfigError, match="variant"):
            load_encoder("bridge:lite7")
