"""Small batched 2-D geometry helpers."""

from __future__ import annotations

import torch
from torch import Tensor


def rotate(vectors: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """Rotate (..., 2) vectors by the angle whose ``cos`` and ``sin`` broadcast against (...)."""
    x, y = vectors[..., 0], vectors[..., 1]
    return torch.stack([cos * x - sin * y, sin * x + cos * y], dim=-1)
