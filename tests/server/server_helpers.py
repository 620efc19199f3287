"""Helpers of the server tests (the fixtures are in conftest.py)."""

from __future__ import annotations

import io
import shutil
import tarfile
import zipfile
from dataclasses import dataclass
from pathlib import Path

from fastapi.testclient import TestClient

from insitu.server import ServerSettings, create_app
from insitu.store import Store
from insitu.synth.oracle import OracleEncoder

TOKEN = "test-token-0123456789abcdef"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
VOXEL = 0.08
API = "/api/v1"


@dataclass
class Synth:
    day1: Path
    day2: Path
    vocab: Path
    encoder: OracleEncoder


STUFF = ("floor", "wall", "ceiling")


def make_synth(
    root: Path,
    *,
    room_seed: int,
    n_objects: int,
    n_frames: int,
    width: int,
    height: int,
    seed: int,
) -> Synth:
    """Day 1 and day 2 of a synthetic room (one object moved, one removed, one added) as
    captures under ``root``, the vocabulary file (stuff marked) and the oracle encoder."""
    from insitu.synth import CLASS_NAMES, make_day2, make_room, write_capture

    room = make_room(room_seed, n_objects=n_objects)
    room2, changes = make_day2(room, 5, n_moved=1, n_removed=1, n_added=1)
    size = {"n_frames": n_frames, "width": width, "height": height, "seed": seed}
    day1 = write_capture(room, root / "day1", **size)
    day2 = write_capture(room2, root / "day2", changes=changes, **size)
    vocab = root / "classes.txt"
    vocab.write_text("\n".join(n + (" [stuff]" if n in STUFF else "") for n in CLASS_NAMES))
    return Synth(day1, day2, vocab, OracleEncoder([day1, day2], dim=16))


def seed_space(data: Path, space: str, synth: Synth, *, voxel: float, description: str) -> Path:
    """A data directory ``data`` with ``space``: v000 = day 1, v001 = day 2 (processed with
    the oracle encoder); returns ``data``."""
    from insitu.fusion import FusionConfig
    from insitu.spaces import ProcessOptions, process_capture

    opts = ProcessOptions(fusion=FusionConfig(voxel_size_m=voxel), vocabulary_file=str(synth.vocab))
    with Store(data) as store:
        store.create_space(space, description=description)
        for cap in (synth.day1, synth.day2):
            process_capture(store, space, cap, opts, encoder=synth.encoder, progress=False)
    return data


def zip_folder(folder: Path, prefix: str | None = None) -> bytes:
    """A zip of ``folder`` with its files under ``prefix/`` (default: the folder's name)."""
    prefix = folder.name if prefix is None else prefix
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for p in sorted(folder.iterdir()):
            zf.write(p, f"{prefix}/{p.name}" if prefix else p.name)
    return buf.getvalue()


def tar_folder(folder: Path, mode: str = "w:gz") -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode=mode) as tf:
        tf.add(folder, arcname=folder.name)
    return buf.getvalue()


def settings_for(synth: Synth, data: Path, **overrides) -> ServerSettings:
    values = {
        "data": data,
        "token": TOKEN,
        "encoder": OracleEncoder.name,
        "vocabulary_file": str(synth.vocab),
        "voxel_size_m": VOXEL,
        "sse_interval_s": 0.05,
    } | overrides
    return ServerSettings(**values)


def copy_data(seeded: Path, dest: Path) -> Path:
    shutil.copytree(seeded, dest, ignore=shutil.ignore_patterns("*.lock"))
    return dest


def client_for(synth: Synth, data: Path, *, with_encoder=None, **overrides) -> TestClient:
    """A TestClient (token set; use it as a context manager) of an app over ``data``."""
    enc = with_encoder or synth.encoder
    app = create_app(settings_for(synth, data, **overrides), encoder_factory=lambda _: enc)
    client = TestClient(app, raise_server_exceptions=False)
    client.headers.update(AUTH)
    return client


def wait_job(client: TestClient, job_id: str, timeout_s: float = 60.0) -> dict:
    """Poll a job until it has finished; return it."""
    import time

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        job = client.get(f"{API}/jobs/{job_id}").json()
        if job["finished"]:
            return job
        time.sleep(0.05)
    raise AssertionError(f"job {job_id} did not finish in {timeout_s} s: {job}")


def snapshot(data: Path) -> dict:
    """Everything a client could see of a data directory, to compare before / after."""
    with Store(data) as store:
        out: dict = {"spaces": [(s.name, s.description, s.n_versions) for s in store.list_spaces()]}
        for s in store.list_spaces():
            for v in store.list_versions(s.name):
                out[f"{s.name}/{v.name}"] = (
                    v.manifest,
                    store.list_objects(s.name, v.name),
                    [
                        lab.to_dict()
                        for lab in store.list_labels(s.name, v.name, include_undone=True)
                    ],
                )
        out["jobs"] = [(j.id, j.state) for j in store.list_jobs()]
    files = sorted(
        str(p.relative_to(data))
        for p in data.rglob("*")
        if p.is_file()
        and not any(part in (".insitu",) for part in p.relative_to(data).parts)
        and not p.name.startswith("insitu.sqlite")
        and p.relative_to(data).parts[:2] != (".server", "token")
    )
    out["files"] = files
    return out


class SlowEncoder:
    """Wraps an encoder and spends ``delay_s`` before each image, so a job runs long enough to
    be cancelled or killed in the middle: asleep, or (``busy``) computing matrix products on
    the CPU like a real vision model."""

    def __init__(self, inner, delay_s: float, *, busy: bool = False) -> None:
        self.inner, self.delay_s, self.busy = inner, delay_s, busy
        self.name, self.dim = inner.name, inner.dim

    def encode_text(self, texts):
        return self.inner.encode_text(texts)

    def encode_image_dense(self, rgb):
        import time

        if self.busy:
            import torch

            a = torch.randn(384, 384)
            end = time.monotonic() + self.delay_s
            while time.monotonic() < end:
                a = torch.tanh(a @ a)
        else:
            time.sleep(self.delay_s)
        return self.inner.encode_image_dense(rgb)


class TinyEncoder:
    """A deterministic encoder for any image (colour projected to 8-d), for the demo test."""

    name = "tiny-test"
    dim = 8

    def __init__(self) -> None:
        import numpy as np

        self._proj = np.random.default_rng(0).standard_normal((3, self.dim)).astype("float32")

    def encode_text(self, texts):
        import hashlib

        import numpy as np
        import torch

        rows = []
        for t in texts:
            seed = int.from_bytes(hashlib.sha256(t.encode()).digest()[:8], "little")
            v = np.random.default_rng(seed).standard_normal(self.dim)
            rows.append(v / np.linalg.norm(v))
        return torch.from_numpy(np.array(rows, dtype="float32").reshape(-1, self.dim))

    def encode_image_dense(self, rgb):
        import numpy as np
        import torch

        from insitu.models.base import FeatureMap

        H, W = rgb.shape[:2]
        small = rgb[::8, ::8].astype("float32") / 255 - 0.5
        f = small @ self._proj
        f /= np.linalg.norm(f, axis=-1, keepdims=True) + 1e-6
        return FeatureMap.regular(torch.from_numpy(np.ascontiguousarray(f)), (H, W))


class MiniLMOracle:
    """The oracle's image features with MiniLM text embeddings (projected to its width):
    real tokenizer and model on every search, as the default encoder has."""

    def __init__(self, oracle) -> None:
        import numpy as np
        import torch

        from insitu.models.text_minilm import MiniLMText

        self.oracle, self.name, self.dim = oracle, oracle.name, oracle.dim
        self.text = MiniLMText()
        self.proj = torch.from_numpy(
            np.random.default_rng(0).standard_normal((384, oracle.dim)).astype("float32")
        )

    def encode_text(self, texts):
        import torch

        text = torch.from_numpy(self.text.encode(list(texts)))
        return torch.nn.functional.normalize(text @ self.proj, dim=-1)

    def encode_image_dense(self, rgb):
        return self.oracle.encode_image_dense(rgb)
