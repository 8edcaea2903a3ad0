"""Which implementation of a pedestrian model runs: the compiled numba kernel or torch ops.

The scripted models (ORCA, Social Force) each have both, agreeing to float32 rounding. The numba
kernels are fastest on the CPU; the torch versions run wherever the tensors are, with no copy to
the host and no host synchronisation, and are what a GPU world uses.
"""

from __future__ import annotations

import torch

#: ``auto``: numba for CPU tensors, torch for tensors on any other device; ``numba``: always the
#: kernel (other devices' tensors are copied to the CPU and back); ``torch``: always torch ops.
BACKENDS = ("auto", "numba", "torch")


def use_torch(backend: str, device: torch.device) -> bool:
    """Whether a model configured with ``backend`` (one of :data:`BACKENDS`) runs its torch version
    on tensors on ``device``."""
    return backend == "torch" or (backend == "auto" and device.type != "cpu")
