"""OpenCLIP encoders (``openclip:MODEL/PRETRAINED[@CHECKPOINT]``), tiled or dense.

Weights are never downloaded here: they come from a checkpoint file given in the spec, or
from the local caches that ``open_clip.create_model(..., pretrained=TAG)`` fills on a machine
with internet access (the Hugging Face hub cache, or open_clip's ``~/.cache/clip`` for
URL-hosted tags). When none holds them, :class:`WeightsNotFound` says where it looked and
how to bring them over.

Modes:
- ``tiled`` (the paper's): the image is resized to 1024x768 and cut into 256 px tiles at
  stride 128 (a 5x7 grid); each tile is encoded at the model's input size and its vector is
  placed at the tile's true centre, in the original image's pixels.
- ``dense``: one forward pass over the whole image, per-patch features from the last block's
  value path (MaskCLIP / CLIP-Surgery style: ``out_proj(v)`` without query-key attention,
  then ``ln_post`` and ``proj``), positional embeddings interpolated to the image's grid.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

# No hub access from here on: a missing file must fail fast with our message, never hang.
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import torch
import torch.nn.functional as F

from insitu.device import resolve_device
from insitu.errors import ConfigError
from insitu.models.base import FeatureMap, WeightsNotFound
from insitu.models.tiling import TileGrid, check_rgb, fit_long_side, resize, to_tensor

OPENAI_MEAN = (0.48145466, 0.4578275, 0.40821073)
OPENAI_STD = (0.26862954, 0.26130258, 0.27577711)


@dataclass(frozen=True)
class OpenClipConfig:
    """Options of OpenCLIP encoders (``--encoder-opt KEY=VALUE`` on the command line)."""

    mode: str = "tiled"
    """``tiled`` (the paper's tiles, 35 forward passes per frame) or ``dense`` (one pass,
    per-patch features)."""
    tiled_image_wh: tuple[int, int] = (1024, 768)
    """Tiled mode: the image is resized to this (width, height) before tiling."""
    tile_px: int = 256
    """Tiled mode: tile side in resized pixels."""
    tile_stride_px: int = 128
    """Tiled mode: stride between tiles in resized pixels."""
    dense_long_side: int = 448
    """Dense mode: the image is resized so its long side is about this many pixels (a multiple
    of the patch size); cost grows with the square of the token count."""
    batch_size: int = 16
    """Tiles (or texts) per forward pass."""

    def __post_init__(self) -> None:
        if self.mode not in ("tiled", "dense"):
            raise ConfigError(f"openclip mode must be 'tiled' or 'dense', got {self.mode!r}")
        if self.dense_long_side < 32:
            raise ConfigError(f"dense_long_side must be >= 32, got {self.dense_long_side}")
        if self.batch_size < 1:
            raise ConfigError(f"batch_size must be >= 1, got {self.batch_size}")


@dataclass(frozen=True)
class OpenClipSpec:
    """A parsed ``MODEL[/PRETRAINED][@CHECKPOINT]``."""

    model: str
    pretrained: str | None = None
    checkpoint: str | None = None

    @staticmethod
    def parse(arg: str) -> OpenClipSpec:
        head, _, ckpt = arg.partition("@")
        model, _, tag = head.partition("/")
        if not model or (not tag and not ckpt):
            raise ConfigError(
                f"openclip spec {arg!r}: expected MODEL/PRETRAINED (e.g. "
                "ViT-B-16/laion2b_s34b_b88k) and/or MODEL@/path/to/checkpoint"
            )
        return OpenClipSpec(model, tag or None, ckpt or None)

    @property
    def name(self) -> str:
        """The embedding space's identifier: the pretrained tag when there is one, else the
        checkpoint's file name (paths differ between machines, the space does not)."""
        if self.pretrained:
            return f"openclip:{self.model}/{self.pretrained}"
        return f"openclip:{self.model}@{Path(self.checkpoint or '').name}"


_CONFIG_DIR: tempfile.TemporaryDirectory | None = None
"""Where registered configs are written for open_clip to read (it reads them when a folder
is added); removed when the process exits."""


def register_openclip_config(name: str, config: dict) -> None:
    """Make a model architecture (open_clip's JSON config: embed_dim, vision_cfg, text_cfg)
    known to open_clip under ``name``, e.g. a tiny model for tests."""
    import json

    import open_clip

    global _CONFIG_DIR
    if _CONFIG_DIR is None:
        _CONFIG_DIR = tempfile.TemporaryDirectory(prefix="insitu-openclip-configs-")
    folder = Path(_CONFIG_DIR.name)
    (folder / f"{name}.json").write_text(json.dumps(config))
    open_clip.add_model_config(folder)


def hub_cache_dir() -> Path:
    """The Hugging Face hub cache (``$HF_HUB_CACHE``, else ``$HF_HOME/hub``, else
    ``~/.cache/huggingface/hub``)."""
    from huggingface_hub import constants

    return Path(constants.HF_HUB_CACHE)


def clip_url_cache_dir() -> Path:
    """Where open_clip stores URL-hosted weights (``~/.cache/clip``)."""
    return Path(os.path.expanduser("~/.cache/clip"))


def pretrained_cfg(model: str, tag: str) -> dict:
    import open_clip

    return open_clip.get_pretrained_cfg(model, tag) or {}


def find_weights(model: str, tag: str) -> tuple[str | None, list[str]]:
    """(checkpoint path or None, the places looked in) for a pretrained tag."""
    from huggingface_hub import try_to_load_from_cache

    cfg = pretrained_cfg(model, tag)
    looked: list[str] = []
    hub = cfg.get("hf_hub", "")
    if hub:
        # "org/repo/" means open_clip's default file names; "org/repo/file.bin" one file.
        repo, filename = (hub[:-1], "") if hub.endswith("/") else os.path.split(hub)
        names = (
            [filename]
            if filename
            else ["open_clip_model.safetensors", "open_clip_pytorch_model.bin"]
        )
        if filename.endswith((".bin", ".pth")):
            names.insert(0, filename[:-4] + ".safetensors")
        looked.append(str(hub_cache_dir() / f"models--{repo.replace('/', '--')}"))
        for name in names:
            path = try_to_load_from_cache(repo, name, cache_dir=hub_cache_dir())
            if isinstance(path, str) and os.path.isfile(path):
                return path, looked
    url = cfg.get("url", "")
    if url:
        path = clip_url_cache_dir() / os.path.basename(url)
        looked.append(str(path))
        if path.is_file():
            return str(path), looked
    return None, looked


def _missing_message(spec: OpenClipSpec, looked: list[str]) -> str:
    places = "\n".join(f"  - {p}" for p in looked) or "  (no download source is known for it)"
    return (
        f"OpenCLIP weights for {spec.model}/{spec.pretrained} are not on this machine, and "
        f"insitu never downloads them. Looked in:\n{places}\n"
        "To provide them, either:\n"
        "  1. on a machine with internet access run\n"
        f"       python -c \"import open_clip; open_clip.create_model('{spec.model}', "
        f"pretrained='{spec.pretrained}')\"\n"
        "     then copy the folder it fills (the path above, under ~/.cache/huggingface/hub or "
        "~/.cache/clip) to the same place here, or point $HF_HUB_CACHE (or $HF_HOME) at a "
        "folder holding it; or\n"
        "  2. pass a checkpoint file: "
        f"--encoder openclip:{spec.model}/{spec.pretrained}@/path/to/open_clip_pytorch_model.bin\n"
        "The offline default encoder 'bridge' needs no download."
    )


def resolve_checkpoint(spec: OpenClipSpec) -> str:
    """The checkpoint file for ``spec``, or raise :class:`WeightsNotFound`."""
    if spec.checkpoint:
        path = Path(spec.checkpoint).expanduser()
        if path.is_dir():
            files = sorted(
                p for ext in ("*.safetensors", "*.bin", "*.pt", "*.pth") for p in path.glob(ext)
            )
            if len(files) != 1:
                raise WeightsNotFound(
                    f"{path}: expected exactly one checkpoint (.safetensors/.bin/.pt/.pth) in "
                    f"the folder, found {len(files)}; pass the file itself"
                )
            path = files[0]
        if not path.is_file():
            raise WeightsNotFound(f"OpenCLIP checkpoint {path} does not exist")
        return str(path)
    import open_clip

    if not open_clip.get_pretrained_cfg(spec.model, spec.pretrained or ""):
        tags = open_clip.list_pretrained_tags_by_model(spec.model)
        raise ConfigError(
            f"openclip: {spec.model!r} has no pretrained tag {spec.pretrained!r}; known tags: "
            f"{', '.join(tags) or 'none (pass a checkpoint with MODEL@/path)'}"
        )
    path, looked = find_weights(spec.model, spec.pretrained or "")
    if path is None:
        raise WeightsNotFound(_missing_message(spec, looked))
    return path


def load_openclip(
    arg: str, *, config: OpenClipConfig | None = None, device=None
) -> OpenClipEncoder:
    """Build the encoder for ``MODEL/PRETRAINED[@CHECKPOINT]`` from local weights only."""
    import open_clip

    spec = OpenClipSpec.parse(arg)
    if spec.model not in open_clip.list_models():
        raise ConfigError(
            f"openclip: unknown model {spec.model!r}; see open_clip.list_models() "
            "(e.g. ViT-B-16, ViT-B-32, ViT-L-14)"
        )
    ckpt = resolve_checkpoint(spec)
    cfg = pretrained_cfg(spec.model, spec.pretrained) if spec.pretrained else {}
    dev = resolve_device(device)
    try:
        model = open_clip.create_model(
            spec.model,
            pretrained=ckpt,
            device=dev,
            force_quick_gelu=bool(cfg.get("quick_gelu", False)),
            pretrained_image=False,
            pretrained_text=False,
            weights_only=True,
        )
    except (RuntimeError, ValueError, KeyError, OSError, AssertionError) as exc:
        # open_clip reports shape mismatches with assert: same message either way.
        raise ConfigError(
            f"openclip: could not load {ckpt} into {spec.model}: {exc or type(exc).__name__}"
        ) from None
    tokenizer = open_clip.get_tokenizer(spec.model)
    return OpenClipEncoder(
        model,
        tokenizer,
        name=spec.name,
        config=config,
        mean=tuple(cfg.get("mean", OPENAI_MEAN)),
        std=tuple(cfg.get("std", OPENAI_STD)),
        device=dev,
        weights_files=(ckpt,),
    )


def interpolate_pos_embed(
    pos: torch.Tensor, grid: tuple[int, int], new: tuple[int, int]
) -> torch.Tensor:
    """(1 + gh * gw, C) ViT positional embedding (class token first) -> (1 + nh * nw, C)."""
    if tuple(grid) == tuple(new):
        return pos
    cls, patches = pos[:1], pos[1:]
    c = patches.shape[-1]
    patches = patches.reshape(1, grid[0], grid[1], c).permute(0, 3, 1, 2).float()
    patches = F.interpolate(patches, size=new, mode="bicubic", align_corners=False)
    return torch.cat([cls, patches.permute(0, 2, 3, 1).reshape(-1, c).to(pos.dtype)])


def _value_path(block: torch.nn.Module, x: torch.Tensor) -> torch.Tensor:
    """The last block's attention branch without query-key attention: out_proj(v(ln_1 x))."""
    attn = block.attn
    y = block.ln_1(x)
    width = y.shape[-1]
    v = F.linear(y, attn.in_proj_weight[2 * width :], attn.in_proj_bias[2 * width :])
    if hasattr(attn, "ln_inner"):  # open_clip's custom Attention
        v = attn.ln_inner(v)
    out = attn.out_proj(v)
    return block.ls_1(out) if hasattr(block, "ls_1") else out


class OpenClipEncoder:
    """An OpenCLIP model behind the :class:`~insitu.models.Encoder` protocol.

    Args:
        model: an ``open_clip`` CLIP model (weights loaded, or random for benchmarks).
        tokenizer: its tokenizer (``open_clip.get_tokenizer(model_name)``).
        name: the embedding space's identifier (``openclip:MODEL/PRETRAINED``).
        config: mode and tiling options.
        mean, std: the model's input normalisation (RGB, in [0, 1] units).
        device: where to compute; ``None`` picks CUDA when present.
        weights_files: the checkpoint file(s) the weights came from (keys the feature cache).
    """

    def __init__(
        self,
        model: torch.nn.Module,
        tokenizer,
        *,
        name: str,
        config: OpenClipConfig | None = None,
        mean: tuple[float, float, float] = OPENAI_MEAN,
        std: tuple[float, float, float] = OPENAI_STD,
        device=None,
        weights_files: tuple[str, ...] = (),
    ) -> None:
        self.config = config or OpenClipConfig()
        self.weights_files = tuple(weights_files)
        self.device = resolve_device(device)
        self.model = model.to(self.device).eval()
        self.tokenizer = tokenizer
        self.name = name
        visual = model.visual
        self.image_size = tuple(int(s) for s in np.broadcast_to(visual.image_size, 2))
        self.dim = int(visual.output_dim)
        self._mean = torch.tensor(mean, device=self.device).view(1, 3, 1, 1) * 255.0
        self._std = torch.tensor(std, device=self.device).view(1, 3, 1, 1) * 255.0
        scale = getattr(model, "logit_scale", None)
        self.zero_shot_temperature = (
            float(1.0 / scale.detach().exp()) if scale is not None else 0.01
        )
        if self.config.mode == "dense":
            self._check_dense_supported()

    def _check_dense_supported(self) -> None:
        v = self.model.visual
        if not hasattr(v, "conv1") or not hasattr(v, "transformer") or v.attn_pool is not None:
            raise ConfigError(
                f"{self.name}: dense mode needs a plain OpenCLIP ViT image tower "
                f"(got {type(v).__name__}); use mode=tiled"
            )

    @property
    def cache_key(self) -> str:
        c = dataclasses.asdict(self.config)
        return f"{self.name}?" + "&".join(f"{k}={c[k]}" for k in sorted(c) if k != "batch_size")

    @torch.inference_mode()
    def encode_text(self, texts: list[str]) -> torch.Tensor:
        """(N, D) float32 unit vectors, on the CPU."""
        out = []
        for start in range(0, len(texts), self.config.batch_size):
            tokens = self.tokenizer(list(texts[start : start + self.config.batch_size]))
            out.append(
                F.normalize(self.model.encode_text(tokens.to(self.device)).float(), dim=-1).cpu()
            )
        return torch.cat(out) if out else torch.zeros(0, self.dim)

    def _prep(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self._mean) / self._std

    @torch.inference_mode()
    def encode_image_dense(self, rgb: np.ndarray) -> FeatureMap:
        """(h, w, D) unit vectors: tile centres (tiled) or patch centres (dense)."""
        rgb = check_rgb(rgb)
        if self.config.mode == "dense":
            return self._encode_dense(rgb)
        return self._encode_tiled(rgb)

    @torch.inference_mode()
    def encode_images(self, images: list[np.ndarray]) -> torch.Tensor:
        """(N, D) unit vectors from the image tower, one per whole image (e.g. an object
        crop), resized to the model's input size."""
        out = []
        for i in range(0, len(images), self.config.batch_size):
            batch = torch.cat(
                [
                    resize(to_tensor(check_rgb(im), self.device), self.image_size)
                    for im in images[i : i + self.config.batch_size]
                ]
            )
            out.append(
                F.normalize(self.model.encode_image(self._prep(batch)).float(), dim=-1).cpu()
            )
        return torch.cat(out) if out else torch.zeros(0, self.dim)

    def _encode_tiled(self, rgb: np.ndarray) -> FeatureMap:
        c = self.config
        hw = rgb.shape[:2]
        grid = TileGrid.build(
            hw, resize_wh=c.tiled_image_wh, tile_px=c.tile_px, stride_px=c.tile_stride_px
        )
        tiles = grid.crops(to_tensor(rgb, self.device))
        out = []
        for start in range(0, len(tiles), c.batch_size):
            batch = self._prep(resize(tiles[start : start + c.batch_size], self.image_size))
            out.append(F.normalize(self.model.encode_image(batch).float(), dim=-1))
        feats = torch.cat(out).reshape(len(grid.ys), len(grid.xs), -1).cpu()
        x, y = grid.centres(hw)
        return FeatureMap(feats, x, y, hw)

    def _encode_dense(self, rgb: np.ndarray) -> FeatureMap:
        v = self.model.visual
        patch = int(np.broadcast_to(v.patch_size, 2)[0])
        hw = rgb.shape[:2]
        size = fit_long_side(hw, self.config.dense_long_side, patch)
        x = self._prep(resize(to_tensor(rgb, self.device), size))
        tokens = self.dense_tokens(x)[0]  # (gh, gw, D)
        return FeatureMap.regular(F.normalize(tokens.float(), dim=-1).cpu(), hw)

    def dense_tokens(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) normalised images (H, W multiples of the patch size) ->
        (B, H / patch, W / patch, D) projected per-patch features (not normalised)."""
        v = self.model.visual
        t = v.conv1(x.to(v.conv1.weight.dtype))  # (B, C, gh, gw)
        b, c, gh, gw = t.shape
        t = t.reshape(b, c, gh * gw).transpose(1, 2)
        pos = interpolate_pos_embed(v.positional_embedding, v.grid_size, (gh, gw)).to(t.dtype)
        cls = (v.class_embedding.to(t.dtype) + pos[0]).expand(b, 1, c)
        t = v.ln_pre(torch.cat([cls, t + pos[1:]], dim=1))
        blocks = v.transformer.resblocks
        batch_first = getattr(v.transformer, "batch_first", True)
        if not batch_first:
            t = t.transpose(0, 1)
        for block in blocks[:-1]:
            t = block(t)
        if not batch_first:
            t = t.transpose(0, 1)
        t = _value_path(blocks[-1], t)[:, 1:]
        t = v.ln_post(t)
        if v.proj is not None:
            t = t @ v.proj
        return t.reshape(b, gh, gw, -1)
