"""Training throughput with several robots per world, and the robot-steps spent idle.

For each ``--robots`` count R, trains ``--num-envs`` robots (``num_envs / R`` worlds of R robots
and the default 20 SFM pedestrians each) with rsl-rl's PPO for ``--iterations`` timed
iterations after one warm-up iteration, with ``respawn_robots`` on (the training default when
R > 1) and off. Reports env steps/s (robot-steps per second, PPO update included) and the percent
of robot-steps in which a robot had ended and waited for its world to reset (0 with respawn).

    python scripts/bench_multi_robot.py                         # 1, 4 and 8 robots per world, PPO
    python scripts/bench_multi_robot.py --robots 4 --method cvar_bf --iterations 2
    python scripts/bench_multi_robot.py --method cvar_bf --critic team --robot-slots 1   # the team learner
"""

from __future__ import annotations

import contextlib
import io
import time

import torch

from marl_crowd.cli import make_parser, positive_int
from marl_crowd.methods import METHODS
from marl_crowd.training import CRITICS, TrainConfig, make_runner


def measure(
    method: str,
    robots: int,
    respawn: bool,
    num_envs: int,
    steps_per_env: int,
    iterations: int,
    critic: str = "local",
    robot_slots: int = 0,
) -> dict[str, float]:
    """Env steps/s (PPO update included) and idle robot-steps (percent) of one training run with
    ``critic`` (:data:`~marl_crowd.training.CRITICS`) and ``robot_slots`` of the observed agents kept
    for robots (with one robot per world there are none to keep)."""
    world = {"num_robots": robots, "respawn_robots": respawn}
    if robot_slots and robots > 1:
        world |= {"num_obstacles": robot_slots + 2, "num_robot_obstacles": robot_slots}
    cfg = TrainConfig(
        method=method,
        num_envs=num_envs,
        steps_per_env=steps_per_env,
        critic=critic if robots > 1 else "local",  # a team of one is its own critic
        world=world,
    )
    with contextlib.redirect_stdout(io.StringIO()):  # rsl-rl prints the model architectures
        runner, env = make_runner(cfg)
        runner.learn(1)
    idle, steps, step = [0], [0], env.step

    def counting_step(actions: torch.Tensor):
        idle[0] += int((~env.world.present[:, :robots]).sum())
        steps[0] += env.num_envs
        return step(actions)

    env.step = counting_step  # type: ignore[method-assign]  # counts the steps the runner takes; no wrapper env
    start = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        runner.learn(iterations)
    wall = time.perf_counter() - start
    return {"steps_per_s": iterations * steps_per_env * num_envs / wall, "idle": 100.0 * idle[0] / steps[0]}


def main(argv: list[str] | None = None) -> None:
    parser = make_parser(__doc__, world_options=False)  # --threads, applied when parsed
    parser.add_argument(
        "--robots", type=positive_int, nargs="+", default=[1, 4, 8], help="robots per world (default 1 4 8)"
    )
    parser.add_argument("--method", choices=METHODS, default="ppo")
    parser.add_argument(
        "--num-envs", type=positive_int, default=512, help="robots in all worlds (a multiple of each R)"
    )
    parser.add_argument("--steps-per-env", type=positive_int, default=32)
    parser.add_argument("--iterations", type=positive_int, default=3)
    parser.add_argument(
        "--critic", choices=CRITICS, default="local", help="the critic with several robots per world (default local)"
    )
    parser.add_argument(
        "--robot-slots",
        type=int,
        default=0,
        help="observed agents kept for robots, K_r (then K = K_r + 2, as docs/multi_robot.md trains; default 0)",
    )
    args = parser.parse_args(argv)
    if args.robot_slots < 0:
        parser.error(f"--robot-slots must be >= 0, got {args.robot_slots}")
    bad = [r for r in args.robots if args.num_envs % r]
    if bad:
        parser.error(f"--robots must divide --num-envs ({args.num_envs}); got {bad}")

    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} thread(s); method {args.method}, critic "
        f"{args.critic} (local with 1 robot), robot slots {args.robot_slots}; {args.num_envs} "
        f"robots x {args.steps_per_env} steps per iteration, {args.iterations} timed iterations, 20 SFM pedestrians "
        "per world, paper scenario, single integrator\n"
    )
    print(
        "| robots / world | worlds | respawn | env steps/s (incl. PPO update) | idle robot-steps (%) |\n"
        "|---:|---:|---|---:|---:|"
    )
    for robots in args.robots:
        for respawn in (True, False):
            r = measure(
                args.method,
                robots,
                respawn,
                args.num_envs,
                args.steps_per_env,
                args.iterations,
                args.critic,
                args.robot_slots,
            )
            print(
                f"| {robots} | {args.num_envs // robots} | {'on' if respawn else 'off'} | {r['steps_per_s']:,.0f} | "
                f"{r['idle']:.1f} |",
                flush=True,
            )
