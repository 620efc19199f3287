"""Batch files: checked before anything runs, relative paths, one failure does not stop the rest."""

from __future__ import annotations

import json

import pytest
from execution_helpers import broken_copy

from insitu.batch import load_batch
from insitu.cli import main
from insitu.errors import ConfigError
from insitu.models.cache import default_cache_dir
from insitu.store import Store


def write(path, text: str):
    path.write_text(text)
    return path


def test_load_batch_merges_defaults_and_resolves_paths(tmp_path):
    f = write(
        tmp_path / "b.yaml",
        """
backend: ray
address: auto
workers: 3
defaults:
  encoder: bridge:lite0
  voxel: 0.05
  stride: 2
  vocabulary: classes.txt
captures:
  - {capture: scans/a, space: a}
  - {capture: /abs/b, space: b, stride: 1, max_frames: 10, weights: quality, no_cache: true}
""",
    )
    spec = load_batch(f)
    assert (spec.backend, spec.address, spec.backend_options()) == ("ray", "auto", {"workers": 3})
    a, b = spec.jobs
    assert a.capture == tmp_path / "scans" / "a" and str(b.capture) == "/abs/b"
    assert a.options.encoder == "bridge:lite0" and a.options.fusion.voxel_size_m == 0.05
    assert a.options.vocabulary_file == str(tmp_path / "classes.txt")
    assert (a.options.capture.stride, b.options.capture.stride) == (2, 1)
    assert b.options.capture.max_frames == 10 and b.options.fusion.weight_mode == "quality"
    # As insitu process: the user feature cache unless the entry says no_cache.
    assert (a.options.cache_dir, b.options.cache_dir) == (str(default_cache_dir()), None)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("captures: []", r"captures: List should have at least 1 item"),
        ("captures:\n  - {capture: a}", r"captures\[0\]\.space: Field required"),
        ("captures:\n  - {capture: a, space: s, strde: 2}", r"captures\[0\]\.strde: Extra inputs"),
        (
            "captures:\n  - {capture: a, space: s, stride: two}",
            r"captures\[0\]\.stride: Input should be a valid integer",
        ),
        (
            "backend: spark\ncaptures:\n  - {capture: a, space: s}",
            r"backend: Input should be 'local' or 'ray'",
        ),
        ("captures: [unclosed", r"not valid YAML"),
        ("- just a list", r"expected a mapping"),
        (
            "defaults: {voxel: 5}\ncaptures:\n  - {capture: a, space: s}",
            r"captures\[0\] \(s\): voxel_size_m must be in",
        ),
    ],
)
def test_bad_batch_files_name_the_entry_and_field(tmp_path, text, message):
    f = write(tmp_path / "bad.yaml", text)
    with pytest.raises(ConfigError, match=rf"bad\.yaml: .*{message}"):
        load_batch(f)


def test_missing_batch_file_is_a_clear_error(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_batch(tmp_path / "nope.yaml")


def test_cli_batch_goes_on_after_a_failure(capture, vocabulary_file, tmp_path, capsys):
    broken_copy(capture, tmp_path / "broken", frame=1)
    f = write(
        tmp_path / "batch.yaml",
        f"""
defaults: {{encoder: "bridge:lite0", voxel: 0.05, max_frames: 4, device: cpu,
           vocabulary: "{vocabulary_file}"}}
captures:
  - {{capture: broken, space: hall}}
  - {{capture: "{capture}", space: kitchen}}
  - {{capture: missing, space: attic}}
""",
    )
    rc = main(
        [
            "batch",
            str(f),
            "--data",
            str(tmp_path / "data"),
            "--summary",
            str(tmp_path / "s.json"),
            "--no-progress",
        ]
    )
    out = capsys.readouterr().out
    assert rc == 1  # some captures failed
    assert "3 captures on the local backend" in out
    assert "1 of 3 captures processed, 2 failed" in out
    summary = {r["space"]: r for r in json.loads((tmp_path / "s.json").read_text())}
    assert "frame-000001.depth.png" in summary["hall"]["error"]
    assert "not a folder" in summary["attic"]["error"]
    assert summary["kitchen"]["ok"] and summary["kitchen"]["frames"] == 4
    assert [s.name for s in Store(tmp_path / "data").list_spaces()] == ["kitchen"]
