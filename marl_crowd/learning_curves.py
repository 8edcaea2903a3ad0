"""Learning curves of a training run, read back from its TensorBoard logs.

The scalars are rsl-rl's (losses, rewards) and the VecEnv's episode and safety-layer metrics,
logged once per iteration; :func:`steps_per_iteration` turns iterations into environment steps.
"""

from __future__ import annotations

#: (TensorBoard tag, axis label) of the curves worth plotting, in panel order.
PANELS = [
    ("/episode/success_rate", "SR (%)"),
    ("/episode/collision_rate", "CR (%)"),
    ("/episode/timeout_rate", "timeout rate (%)"),
    ("/episode/discounted_return", "discounted return"),
    ("/safety/beta", "mean Σβ"),
    ("/safety/delta_r", "mean ΔR (m)"),
]


def read_scalars(run_dir: str) -> dict[str, list[tuple[int, float]]]:
    """Every scalar tag of the run's TensorBoard events: tag -> [(iteration, value)]."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator  # the rl extra

    events = EventAccumulator(run_dir, size_guidance={"scalars": 0})
    events.Reload()
    return {tag: [(e.step, e.value) for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]}


def steps_per_iteration(run_dir: str) -> int:
    """Environment steps of one iteration of the run (num_envs x steps_per_env of its config);
    FileNotFoundError or ValueError naming what is missing or wrong."""
    from marl_crowd.training import load_config

    cfg = load_config(run_dir)
    return cfg.num_envs * cfg.steps_per_env


def curve(run_dir: str, tag: str) -> list[tuple[int, float]]:
    """(environment steps, value) of one scalar of a run; empty when it was never logged."""
    scale = steps_per_iteration(run_dir)
    return [(step * scale, value) for step, value in read_scalars(run_dir).get(tag, [])]
