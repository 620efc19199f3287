"""``insitu encode`` / ``insitu models`` / ``insitu segment`` on a real capture, with a toy encoder."""

from __future__ import annotations

import json

import pytest
from encoder_fakes import FakeEncoder

from insitu.cli import main
from insitu.models import register_encoder, unregister_encoder


@pytest.fixture
def toy():
    made = []

    def factory(arg, *, device=None, options=None):
        made.append(FakeEncoder("toy"))
        return made[-1]

    register_encoder("toy", factory)
    yield made
    unregister_encoder("toy")


def test_encode_fills_then_reuses_the_cache(redkitchen, tmp_path, toy, capsys):
    args = [
        "encode",
        str(redkitchen),
        "--encoder",
        "toy",
        "--cache",
        str(tmp_path),
        "--max-frames",
        "3",
    ]
    assert main(args) == 0
    assert "3 encoded, 0 already cached" in capsys.readouterr().out
    assert main(args) == 0
    assert "0 encoded, 3 already cached" in capsys.readouterr().out
    assert toy[0].image_calls == 3 and toy[1].image_calls == 0


def test_encode_uses_insitu_cache_env(redkitchen, tmp_path, toy, monkeypatch, capsys):
    monkeypatch.setenv("INSITU_CACHE", str(tmp_path))
    assert main(["encode", str(redkitchen), "--encoder", "toy", "--max-frames", "1"]) == 0
    assert str(tmp_path) in capsys.readouterr().out


def test_bad_encoder_is_an_error_message(redkitchen, capsys):
    assert main(["encode", str(redkitchen), "--encoder", "nope", "--max-frames", "1"]) == 1
    assert "unknown encoder" in capsys.readouterr().err


def test_models_lists_weights(capsys):
    assert main(["models", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    specs = {e["spec"]: e for e in out["encoders"]}
    assert specs["bridge"]["weights_present"] is True
    assert specs["openclip:ViT-B-16/laion2b_s34b_b88k"]["locations"]
    assert main(["models"]) == 0
    assert "bridge:lite0" in capsys.readouterr().out


def test_segment_with_extra_classes(redkitchen, tmp_path, toy, capsys):
    vocab = tmp_path / "v.txt"
    vocab.write_text("chair\nwall [stuff]\n")
    args = [
        "segment",
        str(redkitchen),
        "--encoder",
        "toy",
        "--no-cache",
        "--max-frames",
        "2",
        "--vocabulary",
        str(vocab),
        "--add-classes",
        "mug",
        "--top",
        "2",
    ]
    assert main(args) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 2 and lines[0].startswith("frame-000000:") and "%" in lines[0]
