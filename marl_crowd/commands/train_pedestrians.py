"""Train a learned pedestrian by imitating a scripted crowd, and save it as a checkpoint.

Rolls out batched worlds whose pedestrians are driven by a teacher model (``--teacher sfm`` or
``orca``), records (pedestrian observation, teacher's nominal velocity) pairs, fits an MLP by
mean-squared error, and saves it in the learned-pedestrian checkpoint format. The checkpoint then
drives pedestrians anywhere: ``make_world(..., pedestrian_policy="peds.pt")``.

    python scripts/train_pedestrians.py --out runs/peds_sfm.pt --teacher sfm

Pedestrians that learn with PPO instead (social or adversarial, alone or with learning robots):
``scripts/train_pedestrians_rl.py``.
"""

from __future__ import annotations

import os
import time

import torch
from tqdm import tqdm

import marl_crowd
from marl_crowd.cli import make_parser
from marl_crowd.policies.pedestrians import LearnedPedestrian, PedestrianNet, PedestrianObservationSpec
from marl_crowd.policies.pedestrians.learned import observe


def collect(
    teacher: str, num_worlds: int, steps: int, spec: PedestrianObservationSpec, seed: int, **world_kwargs
) -> tuple[torch.Tensor, torch.Tensor]:
    """(observations (S, D), teacher velocities (S, 2)) from ``steps`` batched steps."""
    world = marl_crowd.make_world(num_worlds, seed=seed, pedestrian_policy=teacher, **world_kwargs)
    policy = world.drivers[0].policy
    if policy is None:
        raise ValueError("the teacher must be a pedestrian model, not 'external'")
    robot_still = torch.zeros(num_worlds, world.num_robots, 2)
    observations, targets = [], []
    for _ in tqdm(range(steps), desc=f"rollouts ({teacher})", unit="step"):
        state = world.crowd_state()
        observations.append(observe(state, spec).reshape(-1, spec.size))
        targets.append(policy(state).reshape(-1, 2))
        result = world.step(robot_still)
        if bool(result.world_done.any()):
            world.reset(result.world_done)
    return torch.cat(observations), torch.cat(targets)


def fit(
    net: PedestrianNet,
    observations: torch.Tensor,
    targets: torch.Tensor,
    iterations: int,
    batch_size: int,
    lr: float,
    seed: int,
) -> float:
    """Adam on the mean-squared velocity error; returns the final full-data loss (m²/s²)."""
    gen = torch.Generator().manual_seed(seed)
    optimizer = torch.optim.Adam(net.parameters(), lr=lr)
    with tqdm(range(iterations), desc="fit", unit="it") as bar:
        for i in bar:
            batch = torch.randint(0, observations.shape[0], (batch_size,), generator=gen)
            loss = torch.nn.functional.mse_loss(net(observations[batch]), targets[batch])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            if i % 100 == 0:
                bar.set_postfix(loss=f"{loss.item():.4f}")
    with torch.no_grad():
        return torch.nn.functional.mse_loss(net(observations), targets).item()


def goal_progress(policy: str, num_worlds: int, steps: int, seed: int, **world_kwargs) -> float:
    """Mean reduction of pedestrian goal distance per step (m), new goals excluded."""
    world = marl_crowd.make_world(num_worlds, seed=seed, pedestrian_policy=policy, **world_kwargs)
    R, total = world.num_robots, 0.0
    for _ in range(steps):
        before = (world.positions[:, R:] - world.goals[:, R:]).norm(dim=-1)
        goals = world.goals[:, R:].clone()
        world.step(torch.zeros(num_worlds, R, 2))
        total += (before - (world.positions[:, R:] - goals).norm(dim=-1)).mean().item()
    return total / steps


def main(argv: list[str] | None = None) -> str:
    parser = make_parser(__doc__, world_options=False)
    parser.add_argument("--out", required=True, help="checkpoint path (*.pt); refused if it exists")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing checkpoint")
    parser.add_argument("--teacher", default="sfm", help="pedestrian model to imitate (default sfm)")
    parser.add_argument("--num-worlds", type=int, default=64)
    parser.add_argument("--steps", type=int, default=200, help="batched rollout steps for the data set")
    parser.add_argument("--iterations", type=int, default=2000)
    parser.add_argument("--batch-size", type=int, default=1024)
    parser.add_argument("--lr", type=float, default=3e-3)
    parser.add_argument("--hidden-sizes", type=int, nargs="+", default=[64, 64])
    parser.add_argument("--num-neighbors", type=int, default=4)
    parser.add_argument("--num-pedestrians", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if not args.out.endswith(".pt"):
        parser.error(f"--out must end with .pt, got {args.out!r}")
    if os.path.exists(args.out) and not args.overwrite:
        parser.error(f"{args.out} exists; pass --overwrite to replace it")
    for name in ("num_worlds", "steps", "iterations", "batch_size", "num_neighbors"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")

    torch.manual_seed(args.seed)
    world_kwargs = {"num_pedestrians": args.num_pedestrians}
    spec = PedestrianObservationSpec(num_neighbors=args.num_neighbors)
    start = time.perf_counter()
    observations, targets = collect(args.teacher, args.num_worlds, args.steps, spec, args.seed, **world_kwargs)
    net = PedestrianNet(spec, tuple(args.hidden_sizes))
    loss = fit(net, observations, targets, args.iterations, args.batch_size, args.lr, args.seed)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    net.save(
        args.out,
        metadata={
            "teacher": args.teacher,
            "samples": observations.shape[0],
            "mse": loss,
            "world": world_kwargs,
            "seed": args.seed,
        },
        overwrite=args.overwrite,
    )
    LearnedPedestrian.from_checkpoint(args.out)  # fail now, not at evaluation, if it does not load

    learned = goal_progress(args.out, 32, 100, args.seed + 1, **world_kwargs)
    teacher = goal_progress(args.teacher, 32, 100, args.seed + 1, **world_kwargs)
    print(
        f"\nsaved {args.out}: {observations.shape[0]} samples, final MSE {loss:.4f} (m/s)², "
        f"{time.perf_counter() - start:.0f} s"
    )
    print(f"goal progress per step: learned {learned:.4f} m, teacher ({args.teacher}) {teacher:.4f} m")
    return args.out
