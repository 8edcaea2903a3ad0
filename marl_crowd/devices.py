"""The torch device a user names, checked before anything is built on it."""

from __future__ import annotations

import torch


def check_device(device: str | torch.device) -> torch.device:
    """``device`` as a :class:`torch.device`, or a ValueError naming it and what this machine has
    (``--device cuda`` on a machine without a GPU fails here, not deep inside the first kernel)."""
    try:
        resolved = torch.device(device)
    except (RuntimeError, TypeError) as error:
        raise ValueError(f"device must be a torch device such as 'cpu' or 'cuda:0', got {device!r} ({error})") from None
    available = {"cpu": True, "cuda": torch.cuda.is_available(), "mps": torch.backends.mps.is_available()}
    if not available.get(resolved.type, False):
        have = ", ".join(name for name, ok in available.items() if ok)
        raise ValueError(f"device {str(resolved)!r} is not available on this machine (available: {have})")
    if resolved.type == "cuda" and resolved.index is not None and resolved.index >= torch.cuda.device_count():
        raise ValueError(
            f"device {str(resolved)!r} does not exist: this machine has {torch.cuda.device_count()} "
            f"CUDA device(s), cuda:0 to cuda:{torch.cuda.device_count() - 1}"
        )
    return resolved
