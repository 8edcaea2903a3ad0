"""Train pedestrians with PPO (rsl-rl), alone against scripted robots or together with learning robots.

The pedestrians share one policy, rewarded by ``--objective`` (``social``: goal progress, no
contact, no personal-space intrusion; ``adversarial``: force robot collisions, speed <= v_pref,
no overlap with other pedestrians; see :func:`marl_crowd.rewards.pedestrian_reward`). The result
is a learned-pedestrian checkpoint: ``make_world(..., pedestrian_policy="peds.pt")``.

    python scripts/train_pedestrians_rl.py --out runs/peds_social.pt
    python scripts/train_pedestrians_rl.py --out runs/peds_adv.pt --objective adversarial --robot-controller cbf_qp
    python scripts/train_pedestrians_rl.py --out runs/peds_joint.pt --joint-method ppo --robot-out runs/robot_joint.pt

``--robot-controller`` drives the robots (a controller name or an exported policy file); with
``--joint-method`` the robots learn instead, with that training method's PPO
(:class:`marl_crowd.joint_training.JointTrainer`: one world, two learners, ``--schedule``
``simultaneous`` or ``alternate`` updates) and ``--robot-out`` receives their policy file.
Imitation of a scripted crowd is ``scripts/train_pedestrians.py``.
"""

from __future__ import annotations

import dataclasses
import os
import time

from marl_crowd.cli import USER_ERRORS, make_parser, world_options
from marl_crowd.joint_training import SCHEDULES, JointTrainer
from marl_crowd.methods import METHODS
from marl_crowd.pedestrian_training import PedestrianTrainConfig, make_pedestrian_runner, save_pedestrian_policy
from marl_crowd.training import TrainConfig, add_dataclass_arguments


def main(argv: list[str] | None = None) -> str:
    parser = make_parser(__doc__)
    parser.add_argument("--out", required=True, help="pedestrian checkpoint path (*.pt); refused if it exists")
    parser.add_argument("--overwrite", action="store_true", help="replace existing output files")
    parser.add_argument("--log-dir", help="TensorBoard logs and rsl-rl checkpoints (default: none)")
    parser.add_argument("--joint-method", choices=tuple(METHODS), help="the robots learn too, with this method")
    parser.add_argument("--schedule", choices=SCHEDULES, default="simultaneous", help="joint update schedule")
    parser.add_argument("--robot-out", help="robot policy file of a joint run (*.pt)")
    add_dataclass_arguments(parser, PedestrianTrainConfig, skip=("world",))
    args = parser.parse_args(argv)
    outputs = [args.out] + ([args.robot_out] if args.joint_method else [])
    if args.joint_method and not args.robot_out:
        parser.error("--joint-method needs --robot-out (where the robots' policy goes)")
    for path in outputs:
        if not path.endswith(".pt"):
            parser.error(f"output files must end with .pt, got {path!r}")
        if os.path.exists(path) and not args.overwrite:
            parser.error(f"{path} exists; pass --overwrite to replace it")
    fields = {f.name for f in dataclasses.fields(PedestrianTrainConfig)} - {"world"}
    try:
        cfg = PedestrianTrainConfig(**{name: getattr(args, name) for name in fields}, world=world_options(parser, args))
    except USER_ERRORS as error:
        parser.error(str(error))
    for path in outputs:
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)

    start = time.perf_counter()
    if args.joint_method:
        robots = TrainConfig(
            method=args.joint_method,
            num_envs=cfg.num_worlds * cfg.world_config.num_robots,
            steps_per_env=cfg.steps_per_env,
            seed=cfg.seed,
            device=cfg.device,
            world=dict(cfg.world),
        )
        trainer = JointTrainer(robots, cfg, schedule=args.schedule, log_dir=args.log_dir)
        trainer.learn(cfg.iterations)
        trainer.export(args.robot_out, args.out, overwrite=args.overwrite)
        print(f"saved {args.robot_out} (robots, {args.joint_method})")
    else:
        runner, env = make_pedestrian_runner(cfg, log_dir=args.log_dir)
        runner.learn(cfg.iterations)
        save_pedestrian_policy(runner, env, cfg, args.out, overwrite=args.overwrite)
    print(f"saved {args.out} (pedestrians, {cfg.objective}), {time.perf_counter() - start:.0f} s")
    return args.out
