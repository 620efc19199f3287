"""The oracle encoder (a test utility) conforms to the Encoder protocol and tells the truth."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from insitu.capture import open_capture
from insitu.errors import NotFound
from insitu.models import Encoder
from insitu.synth import load_ground_truth
from insitu.synth.oracle import OracleEncoder, normalize_text


@pytest.fixture(scope="module")
def enc(capture):
    return OracleEncoder(capture, dim=48, cell_px=4)


class TestText:
    def test_protocol_and_unit_norm(self, enc):
        assert isinstance(enc, Encoder) and enc.name == "oracle-test-only" and enc.dim == 48
        t = enc.encode_text(["chair", "dining table", "something dangerous to babies"])
        assert t.shape == (3, 48) and t.dtype == torch.float32
        torch.testing.assert_close(t.norm(dim=1), torch.ones(3))
        assert enc.encode_text([]).shape == (0, 48)

    @pytest.mark.parametrize(
        "text",
        ["a photo of a chair.", "A chair", "the chair", "a picture of the chair", "  Chair!"],
    )
    def test_templates_are_stripped(self, enc, text):
        assert normalize_text(text) == "chair"
        torch.testing.assert_close(enc.encode_text([text]), enc.encode_text(["chair"]))

    def test_classes_differ_and_space_is_fixed(self, enc, capture):
        a, b = enc.encode_text(["cup", "bottle"])
        assert abs(float(a @ b)) < 0.6
        other = OracleEncoder(capture, dim=48, seed=5)
        torch.testing.assert_close(other.encode_text(["cup"])[0], a)


class TestImage:
    def test_dense_map_shape_positions_norm(self, enc, capture):
        frame = open_capture(capture).frame(1)
        fm = enc.encode_image_dense(frame.rgb)
        H, W = frame.rgb.shape[:2]
        assert fm.features.shape == (H // 4, W // 4, 48) and fm.image_hw == (H, W)
        torch.testing.assert_close(fm.features.norm(dim=-1), torch.ones(H // 4, W // 4))
        x, y = fm.x.numpy(), fm.y.numpy()
        assert np.all(np.diff(x) > 0) and np.all(np.diff(y) > 0)
        assert x.min() >= 0 and x.max() <= W - 1 and y.min() >= 0 and y.max() <= H - 1
        again = enc.encode_frame(capture, 1)
        torch.testing.assert_close(again.features, fm.features)

    def test_text_of_a_class_is_closest_to_its_cells(self, enc, capture):
        gt = load_ground_truth(capture)
        cls = {o.instance_id: o.class_name for o in gt.room.all_objects()}
        names = sorted(set(cls.values()))
        text = enc.encode_text(names)
        for k in range(2):
            fm = enc.encode_frame(capture, k)
            inst = np.asarray(Image.open(capture / f"frame-{k:06d}.instance.png"))
            # majority instance of each 4 x 4 cell
            h, w = fm.features.shape[:2]
            blocks = inst[: h * 4, : w * 4].reshape(h, 4, w, 4).transpose(0, 2, 1, 3)
            blocks = blocks.reshape(h * w, 16)
            major = [np.bincount(b).argmax() for b in blocks]
            truth = np.array([names.index(cls[int(i)]) for i in major])
            sim = fm.features.reshape(-1, 48) @ text.T
            assert np.mean(sim.argmax(dim=1).numpy() == truth) == 1.0
            for c in np.unique(truth):
                own = sim[truth == c, c].mean()
                rest = sim[truth != c, c].mean() if np.any(truth != c) else -1
                assert own > rest + 0.5

    def test_unknown_image(self, enc, capture):
        rgb = open_capture(capture).frame(0).rgb.copy()
        rgb[0, 0] ^= 1
        with pytest.raises(NotFound):
            enc.encode_image_dense(rgb)
