"""World-steps per second of the batched crowd world, printed as a table.

A world-step is one world advanced by dt, including pedestrian model, motion noise, robot
dynamics, collisions, rewards, observations and the resets of finished worlds. Robots drive
straight at their goals (the cost of the controller is not counted).

    python scripts/bench_world.py --batch-sizes 1 64 1024 4096 --num-pedestrians 20
    python scripts/bench_world.py --pedestrian-policy orca orca_rvo2 --batch-sizes 1 64 1024

Several pedestrian policies give one pair of columns each (``orca_rvo2`` is RVO2 itself, world by
world, for comparison with the batched ``orca``). ``--model-only`` times the pedestrian model
alone on a world's crowd state, to separate its cost from the rest of the world step.
"""

from __future__ import annotations

import time

import torch

import marl_crowd
from marl_crowd.cli import make_parser


def world_steps_per_second(num_worlds: int, steps: int, warmup: int, device: str, **world_kwargs) -> float:
    world = marl_crowd.make_world(num_worlds, device=device, seed=0, **world_kwargs)
    controller = marl_crowd.make_controller("goal_seeking", world)
    observations = world.reset()
    actions = controller(observations)
    for i in range(warmup + steps):
        if i == warmup:
            start = time.perf_counter()
        result = world.step(actions)
        observations = world.reset(result.world_done) if bool(result.world_done.any()) else result.observations
        actions = controller(observations)
    if device != "cpu":
        torch.cuda.synchronize()
    return steps * num_worlds / (time.perf_counter() - start)


def model_steps_per_second(num_worlds: int, steps: int, warmup: int, device: str, **world_kwargs) -> float:
    """World-steps/s of the pedestrian model alone, on the crowd state of worlds that walked ``warmup`` steps."""
    world = marl_crowd.make_world(num_worlds, device=device, seed=0, **world_kwargs)
    for _ in range(warmup):
        world.step(torch.zeros(num_worlds, world.num_robots, 2, device=device))
    model, state = world.drivers[0].policy, world.crowd_state()
    model(state)
    start = time.perf_counter()
    for _ in range(steps):
        model(state)
    if device != "cpu":
        torch.cuda.synchronize()
    return steps * num_worlds / (time.perf_counter() - start)


def main(argv: list[str] | None = None) -> None:
    parser = make_parser(__doc__, world_options=False)
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 64, 1024, 4096])
    parser.add_argument("--num-pedestrians", type=int, default=20)
    parser.add_argument("--pedestrian-policy", nargs="+", default=["sfm"], help="one or more pedestrian policies")
    parser.add_argument("--robot-model", default="single_integrator")
    parser.add_argument("--seconds", type=float, default=3.0, help="approximate time per batch size and policy")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--model-only", action="store_true", help="time the pedestrian model alone")
    args = parser.parse_args(argv)
    measure = model_steps_per_second if args.model_only else world_steps_per_second

    policies = args.pedestrian_policy
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, device {args.device}; "
          f"1 {args.robot_model} robot + {args.num_pedestrians} {' / '.join(policies)} pedestrians"
          f"{'; pedestrian model only' if args.model_only else ''}\n")
    prefix = (lambda name: f"{name} ") if len(policies) > 1 else (lambda name: "")  # noqa: E731
    columns = [f"{prefix(name)}{column}" for name in policies for column in ("world-steps/s", "ms per batched step")]
    print("| B | " + " | ".join(columns) + " |\n|---:|" + "---:|" * len(columns))
    for batch in args.batch_sizes:
        cells = []
        for policy in policies:
            kwargs = dict(num_pedestrians=args.num_pedestrians, pedestrian_policy=policy, robot_model=args.robot_model)
            probe = measure(batch, 5, 2, args.device, **kwargs)
            steps = max(10, int(args.seconds * probe / batch))
            rate = measure(batch, steps, 5, args.device, **kwargs)
            cells += [f"{rate:,.0f}", f"{1000 * batch / rate:.2f}"]
        print(f"| {batch} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
