"""Multi-process training: where this process stands in a ``torchrun`` launch and what its rank gets.

``torchrun --nproc_per_node N scripts/train.py ...`` starts N processes (ranks) with ``WORLD_SIZE``,
``RANK``, ``LOCAL_RANK`` and ``LOCAL_WORLD_SIZE`` set; rsl-rl's distributed mode reads the first
three, broadcasts rank 0's parameters when ``learn`` starts and averages the gradients (and the
KL, the observation normalisers' moments) over the ranks at every update. What each rank gets:

* its share of the run's robots: ``TrainConfig.num_envs`` is the **total** over the ranks, so an
  N-rank run has the batch, the mini-batch sizes and the environment steps per iteration of a
  1-rank run of the same config (rsl-rl's logger counts all ranks' steps);
* its own worlds and sampling noise: world batch and torch's global RNG seeded ``seed + rank``
  (rank 0 of a run is the 1-rank run's seed);
* its device: ``cuda:LOCAL_RANK`` for a CUDA run (NCCL), the CPU otherwise (gloo);
* its share of the machine's CPU threads when the budget is ``auto``: the CPUs over the ranks on
  the machine, a fixed budget (several load-following ranks would fight over the cores; torchrun's
  own default, ``OMP_NUM_THREADS=1``, would leave most of a large machine idle).

Rank 0 alone writes (rsl-rl's logger is off on the others), so TensorBoard's episode statistics
are those of rank 0's worlds, while its step counts and steps/s cover all ranks.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class Launch:
    """This process's rank among ``world_size`` (``local_rank`` among ``local_world_size`` on its
    machine); one process without torchrun."""

    world_size: int = 1
    rank: int = 0
    local_rank: int = 0
    local_world_size: int = 1

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Rank 0: the one that writes logs, checkpoints, ``config.json`` and policy files."""
        return self.rank == 0


def _env_int(name: str, default: int) -> int:
    """The integer in environment variable ``name``, ``default`` where it is unset."""
    text = os.environ.get(name)
    try:
        return default if text is None else int(text)
    except ValueError:
        raise ValueError(f"environment variable {name} must be an integer, got {text!r}") from None


def current_launch() -> Launch:
    """The :class:`Launch` torchrun's environment variables describe (none set: one process)."""
    world_size, rank, local_rank = _env_int("WORLD_SIZE", 1), _env_int("RANK", 0), _env_int("LOCAL_RANK", 0)
    local_world_size = _env_int("LOCAL_WORLD_SIZE", 0) or world_size  # unset (or 0): all on one node
    if world_size < 1 or not 0 <= rank < world_size or not 0 <= local_rank < local_world_size <= world_size:
        raise ValueError(
            f"inconsistent torchrun environment: WORLD_SIZE={world_size}, RANK={rank}, "
            f"LOCAL_RANK={local_rank}, LOCAL_WORLD_SIZE={local_world_size} (need 0 <= RANK < "
            f"WORLD_SIZE and 0 <= LOCAL_RANK < LOCAL_WORLD_SIZE <= WORLD_SIZE)"
        )
    return Launch(world_size, rank, local_rank, local_world_size)


def rank_seed(seed: int, rank: int) -> int:
    """The seed of rank ``rank``'s worlds and sampling noise in a run seeded ``seed``."""
    return seed + rank


def rank_num_envs(num_envs: int, num_robots: int, world_size: int) -> int:
    """Each rank's robots when ``num_envs`` robots (the run's total) are split over ``world_size``
    ranks in whole worlds of ``num_robots``."""
    if num_envs % (world_size * num_robots):
        raise ValueError(
            f"num_envs ({num_envs}, the total over the ranks) must be a multiple of WORLD_SIZE x "
            f"num_robots = {world_size} x {num_robots}, so that each rank gets whole worlds"
        )
    return num_envs // world_size


def rank_device(device: str, launch: Launch) -> str:
    """The rank's torch device: ``cuda:LOCAL_RANK`` for a CUDA run of several ranks (rsl-rl's
    rule: one GPU per rank), ``device`` otherwise."""
    if not launch.distributed or torch.device(device).type != "cuda":
        return device
    index = torch.device(device).index
    if index is not None and index != launch.local_rank:
        raise ValueError(f"device must be 'cuda' under torchrun (each rank uses cuda:LOCAL_RANK), got {device!r}")
    return f"cuda:{launch.local_rank}"


def rank_threads(launch: Launch) -> int:
    """CPU threads for each rank when the budget is ``auto``: this process's CPUs shared evenly by
    the ranks on the machine (at least one)."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cpus = os.cpu_count() or 1
    return max(1, cpus // launch.local_world_size)


def end_distributed() -> None:
    """Close the process group, if one was started (torch warns about one left open)."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()
