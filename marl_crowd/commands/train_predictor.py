"""Train the "inferred" trajectory predictor on the simulator's own pedestrians, and save it.

Rolls out batched worlds (by default the paper's: SFM crowd, the paper's GMM motion noise; the
robots stand still, which the pedestrians ignore unless told to react to robots), records the
states, cuts them into samples -- a pedestrian's state and nearest neighbours at t, its positions
at t + 1..t + H --, fits the predictor (:mod:`marl_crowd.policies.prediction.learned`) by mean-squared
position error and saves it in the predictor checkpoint format. Held-out worlds (another seed)
then measure the average displacement error of the learned and the constant-velocity predictor,
on all pedestrians and on the turning ones (nominal velocity turning more than
``--turn-degrees`` within the horizon); the figures go into the checkpoint's metadata.

    python scripts/train_predictor.py --out runs/predictor.pt
    python scripts/train.py --method crowdnav_inferred --predictor runs/predictor.pt
"""

from __future__ import annotations

import math
import os
import time

import torch
from tqdm import tqdm

import marl_crowd
from marl_crowd.cli import make_parser, world_options
from marl_crowd.policies.prediction import (
    PredictorNet,
    PredictorSamples,
    PredictorSpec,
    Trajectories,
    constant_velocity,
)
from marl_crowd.policies.prediction.fit import fit_predictor
from marl_crowd.policies.prediction.trajectories import displacement_error


def collect(num_worlds: int, steps: int, seed: int, **world_kwargs) -> Trajectories:
    """``steps`` consecutive states of ``num_worlds`` worlds, never reset: pedestrians walk on to
    new goals on arrival, robots whose episode ends leave their world."""
    world = marl_crowd.make_world(num_worlds, seed=seed, **world_kwargs)
    if world.external_pedestrians:
        raise ValueError("the predictor learns from scripted pedestrians; pedestrian_policy must not be 'external'")
    still = torch.zeros(num_worlds, world.num_robots, 2)
    positions, velocities, nominal, present = [], [], [], []
    for _ in tqdm(range(steps), desc="rollouts", unit="step", leave=False):
        state = world.crowd_state()
        model = torch.zeros_like(state.goals)
        for group in world.drivers:  # the noise-free velocity of each pedestrian's own model
            assert group.policy is not None  # only external groups have none, refused above
            model[:, group.index] = group.policy(state)[:, group.index]
        positions.append(world.positions.clone())
        velocities.append(world.velocities.clone())
        present.append(world.present.clone())
        nominal.append(model)
        world.step(still)
    return Trajectories(
        torch.stack(positions),
        torch.stack(velocities),
        torch.stack(nominal),
        world.radii.clone(),
        torch.stack(present),
        world.num_robots,
        world.config.dt,
    )


@torch.no_grad()
def held_out_errors(net: PredictorNet, samples: PredictorSamples, turn_degrees: float) -> dict[str, float]:
    """Mean displacement errors (m) of the learned and constant-velocity predictors on ``samples``,
    all and turning ones, and how many samples turn."""
    spec = net.spec
    learned = displacement_error(net.eval()(samples.own, samples.neighbours), samples.targets)
    straight = displacement_error(
        constant_velocity(samples.own[:, :2], samples.own[:, 2:4], spec.horizon, spec.dt), samples.targets
    )
    turning = samples.turn > math.radians(turn_degrees)
    return {
        "ade_learned": learned.mean().item(),
        "ade_constant_velocity": straight.mean().item(),
        "ade_learned_turning": learned[turning].mean().item(),
        "ade_constant_velocity_turning": straight[turning].mean().item(),
        "samples": len(samples),
        "turning_samples": int(turning.sum()),
        "turn_degrees": turn_degrees,
    }


def main(argv: list[str] | None = None) -> str:
    parser = make_parser(__doc__)
    parser.add_argument(
        "--out",
        default="runs/predictor.pt",
        help="checkpoint path (*.pt; default runs/predictor.pt, "
        "where TrainConfig.predictor looks); refused if it exists",
    )
    parser.add_argument("--overwrite", action="store_true", help="replace an existing checkpoint")
    parser.add_argument("--num-worlds", type=int, default=64)
    parser.add_argument("--steps", type=int, default=300, help="recorded steps per world")
    parser.add_argument("--iterations", type=int, default=3000)
    parser.add_argument("--batch-size", type=int, default=1024)
    parser.add_argument("--lr", type=float, default=3e-3)
    parser.add_argument("--hidden-sizes", type=int, nargs="+", default=[64, 64])
    parser.add_argument("--horizon", type=int, default=5, help="predicted steps (CrowdNav++: 5)")
    parser.add_argument("--num-neighbors", type=int, default=4)
    parser.add_argument("--neighbor-radius", type=float, default=5.0, help="m within which neighbours are inputs")
    parser.add_argument("--see-robots", action="store_true", help="robots are neighbours (for reactive crowds)")
    parser.add_argument(
        "--turn-degrees", type=float, default=20.0, help="turn that makes a held-out pedestrian 'turning'"
    )
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if not args.out.endswith(".pt"):
        parser.error(f"--out must end with .pt, got {args.out!r}")
    if os.path.exists(args.out) and not args.overwrite:
        parser.error(f"{args.out} exists; pass --overwrite to replace it")
    for name in ("num_worlds", "iterations", "batch_size"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.steps <= args.horizon:
        parser.error(f"--steps must be > --horizon ({args.horizon}), got {args.steps}")
    world_kwargs = world_options(parser, args)
    try:
        spec = PredictorSpec(
            horizon=args.horizon,
            dt=marl_crowd.world_config(**world_kwargs).dt,
            num_neighbors=args.num_neighbors,
            sensing_radius=args.neighbor_radius,
            see_robots=args.see_robots,
            hidden_sizes=tuple(args.hidden_sizes),
        )
    except ValueError as error:
        parser.error(str(error))

    torch.manual_seed(args.seed)
    start = time.perf_counter()
    samples = collect(args.num_worlds, args.steps, args.seed, **world_kwargs).samples(spec)
    net = PredictorNet(spec)
    mse = fit_predictor(net, samples, args.iterations, args.batch_size, args.lr, args.seed)
    held_out = collect(max(args.num_worlds // 4, 1), args.steps, args.seed + 1, **world_kwargs).samples(spec)
    errors = held_out_errors(net, held_out, args.turn_degrees)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    net.save(
        args.out,
        metadata={"world": world_kwargs, "seed": args.seed, "samples": len(samples), "mse": mse, "held_out": errors},
        overwrite=args.overwrite,
    )
    print(f"\nsaved {args.out}: {len(samples)} samples, final MSE {mse:.5f} m², {time.perf_counter() - start:.0f} s")
    print(
        f"held-out average displacement error over {spec.horizon} steps ({errors['samples']} samples, "
        f"{errors['turning_samples']} turning > {args.turn_degrees:g} deg):"
    )
    print(
        f"  all:     learned {errors['ade_learned']:.4f} m, constant velocity {errors['ade_constant_velocity']:.4f} m"
    )
    print(
        f"  turning: learned {errors['ade_learned_turning']:.4f} m, constant velocity "
        f"{errors['ade_constant_velocity_turning']:.4f} m"
    )
    return args.out
