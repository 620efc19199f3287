"""Whole-image embeddings of image regions (object-centred views), for any encoder.

An encoder that can embed a whole image implements ``encode_images(list of (h, w, 3) uint8)
-> (N, D)`` (the bridge: one classification per crop; OpenCLIP: its image tower), and a
region's embedding is that of its crop. For any other encoder it is the mean of the frame's
dense feature cells whose centres fall inside the region.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F


def encode_regions(
    encoder, images: Sequence[np.ndarray], boxes: Sequence[tuple[int, int, int, int]]
) -> torch.Tensor:
    """(N, D) float32 unit vectors, on the CPU: one per (image, (x0, y0, x1, y1) box)."""
    if len(images) != len(boxes):
        raise ValueError(f"{len(images)} images but {len(boxes)} boxes")
    if not images:
        return torch.zeros((0, encoder.dim), dtype=torch.float32)
    whole = getattr(encoder, "encode_images", None)
    if whole is not None:
        crops = [
            np.ascontiguousarray(im[y0:y1, x0:x1])
            for im, (x0, y0, x1, y1) in zip(images, boxes, strict=True)
        ]
        return F.normalize(whole(crops).float().cpu(), dim=-1)
    rows = []
    for im, (x0, y0, x1, y1) in zip(images, boxes, strict=True):
        fmap = encoder.encode_image_dense(im)
        xs = (fmap.x >= x0) & (fmap.x < x1)
        ys = (fmap.y >= y0) & (fmap.y < y1)
        cells = fmap.features[ys][:, xs].float().reshape(-1, encoder.dim)
        if len(cells) == 0:  # a region smaller than a cell: the nearest cell
            cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
            cells = fmap.features[
                int((fmap.y - cy).abs().argmin()), int((fmap.x - cx).abs().argmin())
            ][None]
        rows.append(cells.float().mean(0))
    return F.normalize(torch.stack(rows).cpu(), dim=-1)
