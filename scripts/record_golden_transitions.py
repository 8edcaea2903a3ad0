"""Record golden transitions from the authors' simulator (issue 25, item 2).

    python scripts/record_golden_transitions.py --peer-repo <clone> --out tests/data/golden_transitions.npz

``<clone>`` is a checkout of the authors' repository
(``anonymousrobotics9666/Reinforcement-Learning-Adaptive-CVaR-Barrier-Function``; the committed
fixture was made from commit ``15e2af3e638ad6dcc2334fb9cb07bcaa78e3e16a``). The script imports their
simulator, so run it with a Python that has their dependencies, not the project's. Their pinned
versions, isolated from the system packages (the committed fixture was recorded with this one):

    python -m venv ../peer-venv
    ../peer-venv/bin/pip install "numpy==1.26.4" "gymnasium==0.29.1" "hydra-core==1.3.2" \\
        "omegaconf==2.3.0" "matplotlib<3.10"

(numpy 2 works too — ``python -m venv --system-site-packages`` and
``pip install --no-deps omegaconf==2.3.0 antlr4-python3-runtime==4.9.3 hydra-core==1.3.2`` — but under
NEP 50 their unicycle heading wrap runs in float32 instead of float64, so a recording differs from the
committed one by an ulp per step; record with numpy 1.26.)

What is recorded: the paper's simulator ``SocialNavVarNum`` (``config/config.yaml``'s default env), for
both robot models and the pedestrians' motion noise (``env.humans.use_gmm``) off and on:

* natural episodes (seeds 100..500, a per-seed mix of goal-seeking, saturating, random and zero actions;
  the last seed drives into the wall), of which a subsample is kept (``select_rows``): the fixture must
  stay small, and 20 x 2 arrays of random floats do not compress;
* crafted states for the branches that episodes rarely reach: success, collision, discomfort, timeout
  (alone and with a collision at step 400), robot and pedestrian wall clamps, pedestrians gated near
  their goals or redrawing them, the unicycle's heading wrap.

One row per transition: the pre-step state as ``CrowdWorld.set_state`` takes it (the pedestrians' goals
as in force for the step, i.e. after the code's start-of-step redraw, and the goals before it), the action,
the post-step state, the observation, reward and done/info flags, and for the noise the social-force
(nominal) velocities, the noise gate and the raw GMM samples, which the test injects into our world
because the two random streams cannot be matched. The file also holds the peer commit and the numpy and
gymnasium versions. ``tests/test_golden_transitions.py`` reads only the file, never this script.
"""

from __future__ import annotations

import argparse
import functools
from pathlib import Path
from typing import Any

import numpy as np
from peer_sim import PeerSimulator  # scripts/peer_sim.py, beside this script

SEEDS = (100, 200, 300, 400, 500)
MAX_STEPS = 400
ACTION_KINDS = ("goal", "saturate", "random", "stay")
CRAFTED_CASES = (
    "success",
    "collision",
    "discomfort",
    "timeout",
    "timeout_collision",
    "robot_wall",
    "human_wall",
    "human_near_goal",
    "heading_wrap",
)
#: The per-axis wall of their env, 6 sqrt(2) + 2 (``social_nav.py``), less a margin for float32 rounding.
WALL = 10.485


def f32(a: Any) -> np.ndarray:
    """A float64 array holding float32-representable values: their env computes in float64, so a state
    rounded this way is exactly what our float32 world is given."""
    return np.asarray(a, dtype=np.float32).astype(np.float64)


class Recorder:
    """Steps the authors' env, with taps on its internals, and collects one row per transition."""

    def __init__(self, repo: Path) -> None:
        self.peer = PeerSimulator(repo)
        from crowd_sim.env.robot.obstacle import SingleIntegrator as HumanIntegrator

        self.tap: dict[str, np.ndarray] = {}
        self.rows: dict[str, list[np.ndarray]] = {}
        # The GMM is reached as a class attribute from social_nav.py, so patching the class taps it
        # without editing their code; the gate is recomputed here exactly as theirs (obstacle.py).
        original = HumanIntegrator.apply_gmm_batch

        def gmm_tap(humans, nominal_actions, states=None, goals=None, radii=None):
            out = original(humans, nominal_actions, states=states, goals=goals, radii=radii)
            dist = np.linalg.norm(np.asarray(goals, float) - np.asarray(states, float), axis=1)
            self.tap["gmm_mask"] = dist >= 2.0 * np.asarray(radii, float)
            self.tap["gmm_sample"] = np.asarray(out, np.float32).copy()
            return out

        HumanIntegrator.apply_gmm_batch = staticmethod(gmm_tap)

    def make_env(self, robot: str, gmm: bool) -> Any:
        """Their env, composed through hydra as their ``scripts/test_env.py`` does, with its taps."""
        env = self.peer.make_env(robot, (f"env.humans.use_gmm={str(gmm).lower()}",))
        social_force = env.sf_helper.action_for_humans

        def sf_tap(*a, **k):
            out = social_force(*a, **k)
            self.tap["nominal"] = np.asarray(out, np.float32).copy()
            return out

        redraw = env._update_obstacle_goals

        def goals_tap():
            # their pedestrians redraw arrived goals at the start of a step, ours at the end of the previous
            # one: record the goals in force for the step (after) and those before, to check the arrival rule
            self.tap["goals_before"] = env.human_goals.copy()
            redraw()
            self.tap["goals_used"] = env.human_goals.copy()

        env.sf_helper.action_for_humans = sf_tap
        env._update_obstacle_goals = goals_tap
        return env

    @staticmethod
    def set_env_state(
        env: Any,
        robot_pos=None,
        theta=None,
        goal=None,
        human_pos=None,
        human_vel=None,
        human_goals=None,
        human_vmax=None,
        step: int | None = None,
    ) -> None:
        """Write a float32-representable state into their env, laid out as their own step leaves it
        (``None`` keeps the current value, rounded to float32)."""
        rp = f32(env.robot_pos if robot_pos is None else robot_pos)
        th = float(env.robot_theta if theta is None else theta)
        env.robot.reset([rp[0], rp[1], th, 0.0])
        # after a step robot_pos aliases the robot's state (the whole array, or its first two entries)
        env.robot_pos = env.robot.state[0:2] if env.robot_type == "unicycle" else env.robot.state
        env.robot_theta = th
        env.goal_pos = f32(env.goal_pos if goal is None else goal)
        env.human_positions = f32(env.human_positions if human_pos is None else human_pos)
        env.human_vels = f32(env.human_vels if human_vel is None else human_vel)
        env.human_goals = f32(env.human_goals if human_goals is None else human_goals)
        env.human_vmaxs = f32(env.human_vmaxs if human_vmax is None else human_vmax)
        for human, vmax in zip(env.humans, env.human_vmaxs, strict=True):
            human.vmax = vmax
        if step is not None:
            env.current_step = int(step)
        env.prev_dist_to_goal = np.linalg.norm(env.robot_pos - env.goal_pos)

    def put(self, key: str, value: Any) -> None:
        self.rows.setdefault(key, []).append(np.asarray(value))

    def record(self, env: Any, action: np.ndarray, meta: dict[str, Any]) -> bool:
        """Step once and store the row; returns their ``terminated``."""
        action = np.asarray(action, np.float32)
        # np.array copies: robot_pos aliases the robot's state, which the step changes in place
        pre = {
            "robot_pos": np.array(env.robot_pos, np.float32),
            "robot_vel": np.array(env.robot_vel, np.float32),
            "theta": np.float32(env.robot_theta),
            "goal": np.array(env.goal_pos, np.float32),
            "human_pos": np.array(env.human_positions, np.float32),
            "human_vel": np.array(env.human_vels, np.float32),
            "human_vmax": np.array(env.human_vmaxs, np.float32),
            "step": np.int16(env.current_step),
        }
        self.tap.clear()
        obs, reward, terminated, _, info = env.step(action)
        for key, value in pre.items():
            self.put("pre_" + key, value)
        redrawn = np.any(self.tap["goals_used"] != self.tap["goals_before"], axis=1)
        self.put("pre_human_goals", np.asarray(self.tap["goals_used"], np.float32))
        # zero where not redrawn: those equal pre_human_goals and would only cost space
        self.put("pre_human_goals_before", np.where(redrawn[:, None], self.tap["goals_before"], 0).astype(np.float32))
        self.put("redrawn", redrawn)
        for key, value in meta.items():
            self.put(key, value)
        self.put("action", action)
        self.put("post_robot_pos", np.array(env.robot_pos, np.float32))
        self.put("post_theta", np.float32(env.robot_theta))
        self.put("post_robot_u", np.array(env.robot.u, np.float32))  # the executed (clipped) control
        self.put("post_human_pos", np.array(env.human_positions, np.float32))
        self.put("post_human_vel", np.array(env.human_vels, np.float32))
        self.put("obs", np.asarray(obs, np.float32))
        self.put("reward", np.float32(reward))
        self.put("done", bool(terminated))
        self.put("success", bool(info["is_success"]))
        self.put("collision", bool(info["is_collision"]))
        self.put("timeout", bool(info["is_timeout"]))
        nominal = self.tap["nominal"]
        self.put("nominal", nominal)
        self.put("gmm_mask", self.tap.get("gmm_mask", np.ones(len(nominal), bool)))
        self.put("gmm_sample", self.tap.get("gmm_sample", np.zeros_like(nominal)))
        return bool(terminated)


def action_for(env: Any, robot: str, kind: str, rng: np.random.Generator) -> np.ndarray:
    """An action of the given kind: single integrator ``[vx, vy]``, unicycle ``[v, omega]``; the
    saturating and wall kinds exceed the limits on purpose, to test the clipping."""
    if kind == "stay":
        return np.zeros(2)
    if kind == "wall":
        return np.array([30.0, 30.0]) if robot == "single_integrator" else np.array([5.0, 0.3])
    if robot == "single_integrator":
        if kind == "goal":
            return env.goal_pos - env.robot_pos
        if kind == "saturate":
            return rng.uniform(-1, 1, 2) * 20.0
        return rng.uniform(-1.5, 1.5, 2)
    if kind == "goal":  # the code's own unicycle nominal input
        return env.robot.nominal_input(env.robot_pos - env.goal_pos, float(env.robot_theta)).reshape(-1)
    if kind == "saturate":
        return rng.choice([-1, 1], 2) * np.array([4.0, 6.0]) * rng.uniform(1, 2, 2)
    return rng.uniform([-1.5, -1.6], [1.5, 1.6])


def crafted(env: Any, robot: str, case: str, rng: np.random.Generator) -> tuple[dict[str, Any], list[np.ndarray]]:
    """The state overrides and the actions of a crafted case, built around the current reset state."""
    uni = robot == "unicycle"
    rp, th = np.array(env.robot_pos, float), float(env.robot_theta)
    hp, hg, hv = env.human_positions.copy(), env.human_goals.copy(), np.zeros_like(env.human_positions)
    ahead = np.array([np.cos(th), np.sin(th)]) if uni else np.array([1.0, 0.0])
    if case == "success":  # the goal within one step (0.3 m single integrator, 0.6 m unicycle)
        return {"goal": rp + (0.7 if uni else 0.4) * ahead}, [np.array([1.5, 0.0]) if uni else 4.0 * ahead] * 2
    if case in ("collision", "timeout_collision"):
        hp[0] = rp + 0.65 * ahead  # overlapping, and walking away: still overlapping after the step
        hg[0] = hp[0] + 5 * ahead
        return {"human_pos": hp, "human_goals": hg, "step": 399 if case == "timeout_collision" else None}, [np.zeros(2)]
    if case == "discomfort":  # within the 0.25 m discomfort band
        hp[0] = rp + 0.85 * ahead
        hg[0] = hp[0] + 5 * ahead
        return {"human_pos": hp, "human_goals": hg}, [np.zeros(2)] * 3
    if case == "timeout":  # standing, then moving at the timeout step (its progress reward differs, #3)
        return {"step": 398}, [np.zeros(2), action_for(env, robot, "goal", rng)]
    if case == "robot_wall":
        return (
            {"robot_pos": [10.42, 0.0], "theta": 0.3} if uni else {"robot_pos": [10.42, 10.42]},
            [np.array([1.5, 0.0]) if uni else np.array([30.0, 30.0])] * 2,
        )
    if case == "human_wall":
        hp[0], hp[1] = [10.45, 0.0], [10.15, 0.0]
        hg[0], hg[1] = [-8.0, 0.5], [-8.0, -0.5]
        hv[0] = [0.3, 0.0]
        return {"human_pos": hp, "human_goals": hg, "human_vel": hv}, [np.zeros(2)] * 2
    if case == "human_near_goal":
        # 0.7 m (1.75 r): gated, not arrived; 0.45 m: arrived and redrawn; 0.49 m: arrived (< r + 0.1);
        # exactly 0.8 m: not gated (>= 2 r)
        for i, dd in enumerate([0.7, 0.45, 0.49, 0.8]):
            hg[i] = hp[i] + np.array([dd, 0.0])
        return {"human_goals": hg}, [np.zeros(2)] * 3
    if case == "heading_wrap":  # the unicycle's theta crosses pi and is wrapped to [-pi, pi)
        return {"theta": 3.05}, [np.array([1.0, 1.5707963])] * 2 + [np.array([0.5, -1.5707963])]
    raise ValueError(case)


def record_all(recorder: Recorder, seeds: tuple[int, ...] = SEEDS) -> dict[str, np.ndarray]:
    """Every transition of every configuration, natural and crafted."""
    for robot in ("single_integrator", "unicycle"):
        uni = robot == "unicycle"
        for gmm in (False, True):
            env = recorder.make_env(robot, gmm)
            meta = functools.partial(dict, model=uni, gmm=gmm)
            for seed in seeds:
                rng = np.random.default_rng(seed)
                env.reset(seed=seed)
                recorder.set_env_state(env)  # round the float64 reset draws to float32
                for t in range(MAX_STEPS):
                    kind = "goal" if t == 0 else ACTION_KINDS[rng.integers(len(ACTION_KINDS))]
                    if seed == seeds[-1] and 0 < t < 60:
                        kind = "wall"
                    row = meta(seed=np.int16(seed), t=np.int16(t), kind=kind, case="natural")
                    if recorder.record(env, action_for(env, robot, kind, rng), row):
                        break
            for c, case in enumerate(CRAFTED_CASES):
                if case == "heading_wrap" and not uni:
                    continue
                seed = 1000 + c
                rng = np.random.default_rng(seed)
                env.reset(seed=seed)
                recorder.set_env_state(env)
                overrides, actions = crafted(env, robot, case, rng)
                recorder.set_env_state(env, **overrides)
                for t, action in enumerate(actions):
                    if recorder.record(
                        env, action, meta(seed=np.int16(seed), t=np.int16(t), kind="crafted", case=case)
                    ):
                        break
            env.close()
    return {key: np.stack(values) for key, values in recorder.rows.items()}


def select_rows(d: dict[str, np.ndarray]) -> np.ndarray:
    """The rows kept in the fixture: every crafted row, and of the natural ones the first step of each
    episode (the second of some), every done step, some goal redraws, and a few wall-clamped and
    noise-gated steps (about 1 KB a row compressed, so about 130 rows)."""
    natural = d["case"] == "natural"
    t = d["t"]
    wall = (np.abs(d["post_robot_pos"]) >= WALL).any(1) | (np.abs(d["post_human_pos"]) >= WALL).any((1, 2))
    gated = d["gmm"] & ~d["gmm_mask"].all(1)
    redraw = d["redrawn"].any(1)
    first = (t == 0) | ((t == 1) & (d["seed"] % 200 == 100))
    keep_natural = first | d["done"] | (redraw & (t % 4 == 0)) | (wall & (t % 30 == 0)) | (gated & (t % 60 == 0))
    return ~natural | keep_natural


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--peer-repo", type=Path, required=True, help="a clone of the authors' repository")
    parser.add_argument("--out", type=Path, default=Path("tests/data/golden_transitions.npz"))
    parser.add_argument("--all", action="store_true", help="keep every transition (large), not the fixture's subsample")
    args = parser.parse_args(argv)
    recorder = Recorder(args.peer_repo)
    commit = recorder.peer.commit
    import gymnasium

    d = record_all(recorder)
    keep = np.ones(len(d["reward"]), bool) if args.all else select_rows(d)
    out = {key: value[keep] for key, value in d.items()}
    out.update(
        commit=np.array(commit),
        numpy_version=np.array(np.__version__),
        gymnasium_version=np.array(gymnasium.__version__),
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(args.out, **out)
    print(
        f"{keep.sum()} of {keep.size} transitions, peer commit {commit}, numpy {np.__version__}, "
        f"gymnasium {gymnasium.__version__} -> {args.out} ({args.out.stat().st_size} bytes)"
    )


if __name__ == "__main__":
    main()
