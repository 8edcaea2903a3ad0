"""Golden transitions from the authors' simulator (issue 25, item 2; docs/fidelity.md, "Golden transitions").

Each row of ``tests/data/golden_transitions.npz`` (made by ``scripts/record_golden_transitions.py``
from the authors' ``SocialNavVarNum``) is a pre-step state, an action and what their step made of it.
Our world is put into the state, steps the action, and must give the same observation (every field),
next positions and velocities, reward and flags, to float32 rounding (their arithmetic is float64).
With the motion noise on, their raw GMM samples are injected in place of ours (the two random streams
cannot be matched), so our gate and clip are what is tested. The known differences of docs/fidelity.md
are asserted as such, not hidden by the tolerances.
"""

import math
from functools import cache
from pathlib import Path

import numpy as np
import pytest
import torch

import marl_crowd.rules.motion_noise as motion_noise_module
from marl_crowd import CrowdWorld, world_config
from marl_crowd.rewards import CODE_DIVISOR, CODE_PROGRESS_WEIGHT
from marl_crowd.rules.pedestrian_policy import pedestrian_velocities

FIXTURE = Path(__file__).parent / "data" / "golden_transitions.npz"
DATA = dict(np.load(FIXTURE))
PEER_COMMIT = "15e2af3e638ad6dcc2334fb9cb07bcaa78e3e16a"
POS_ATOL = 2e-6  # one or two float32 ulps at 8-16 m
VEL_ATOL = 1e-6  # velocities, rewards, headings
MAX_STEPS = 400
SENTINEL = 100.0  # the injected noise sample of a pedestrian their gate left alone: a wrong gate would show


def _row_id(i: int) -> str:
    model = "unicycle" if DATA["model"][i] else "single_integrator"
    return f"{model}-{'noise' if DATA['gmm'][i] else 'no_noise'}-{DATA['case'][i]}-row{i}-t{DATA['t'][i]}"


# (row, step path): both step paths with the noise off, the batched one (where the noise is drawn) with it on
CASES = [
    pytest.param(i, path, id=f"{_row_id(i)}-{path}")
    for i in range(len(DATA["reward"]))
    for path in (("batched",) if DATA["gmm"][i] else ("batched", "fused"))
]


@cache
def _world(unicycle: bool, noise: bool, path: str) -> CrowdWorld:
    cfg = world_config(
        robot_model="unicycle" if unicycle else "single_integrator",
        motion_noise=noise,
        reward_set="paper_code",
        num_obstacles=20,
        robot_heading="code",
        step_path=path,
    )
    return CrowdWorld(1, cfg, seed=0)


def _their_timeout(i: int) -> bool:
    # the code's rule: the step that reaches max_steps is a timeout, whatever else happened on it
    return int(DATA["pre_step"][i]) + 1 >= MAX_STEPS


def test_fixture_records_its_provenance():
    assert str(DATA["commit"]) == PEER_COMMIT
    assert str(DATA["numpy_version"]).startswith("1.26")  # see the recorder's docstring (NEP 50)
    assert str(DATA["gymnasium_version"])
    for unicycle in (False, True):
        for noise in (False, True):
            rows = (DATA["model"] == unicycle) & (DATA["gmm"] == noise)
            cases = set(DATA["case"][rows])
            assert {"natural", "success", "collision", "timeout", "timeout_collision", "robot_wall"} <= cases
            assert DATA["done"][rows].any() and DATA["redrawn"][rows].any()


@pytest.mark.parametrize("i, path", CASES)
def test_golden_transition(i, path, monkeypatch):
    d = {key: value[i] for key, value in DATA.items() if np.ndim(value)}
    unicycle, noise = bool(d["model"]), bool(d["gmm"])
    w = _world(unicycle, noise, path)
    cfg = w.config

    positions = np.concatenate([d["pre_robot_pos"][None], d["pre_human_pos"]])[None]
    velocities = np.concatenate([d["pre_robot_vel"][None], d["pre_human_vel"]])[None]
    goals = np.concatenate([d["pre_goal"][None], d["pre_human_goals"]])[None]
    headings = np.zeros((1, 21), np.float32)
    headings[0, 0] = d["pre_theta"]
    speeds = np.concatenate([[cfg.robot.v_max], d["pre_human_vmax"]])[None]
    w.set_state(
        positions=torch.tensor(positions),
        velocities=torch.tensor(velocities),
        goals=torch.tensor(goals),
        headings=torch.tensor(headings),
        preferred_speeds=torch.tensor(speeds, dtype=torch.float32),
    )
    w.robot_steps[:] = int(d["pre_step"])  # set_state restarts the counters; the timeout rows need theirs
    w.steps[:] = int(d["pre_step"])

    # Their pedestrians redraw arrived goals at the start of a step, ours at the end of the previous one:
    # the recorded goals are those in force for the step, and the redrawn ones must be our arrivals too.
    before = np.where(d["redrawn"][:, None], d["pre_human_goals_before"], d["pre_human_goals"])
    arrived = np.linalg.norm(d["pre_human_pos"] - before, axis=1) < w.pedestrian_goal_tolerance[0].numpy()
    np.testing.assert_array_equal(arrived, d["redrawn"], err_msg="pedestrian arrival rule")

    # the social force at the pre-step state (the nominal velocities the noise perturbs)
    nominal = pedestrian_velocities(w, None)[0].numpy()
    np.testing.assert_allclose(nominal, d["nominal"], rtol=0, atol=VEL_ATOL, err_msg="social-force velocities")

    if noise:
        sample = np.where(d["gmm_mask"][:, None], d["gmm_sample"], SENTINEL).astype(np.float32)

        def recorded_noise(nominal, noise_config, generator):
            return (
                torch.tensor(sample, dtype=nominal.dtype).reshape(nominal.shape),
                torch.zeros(nominal.shape[:-1], dtype=torch.long),
            )

        monkeypatch.setattr(motion_noise_module, "perturb_velocities", recorded_noise)
        # the recorded noise enters through the torch version; its CPU kernel draws its own and is
        # checked against that version in tests/test_rules.py
        monkeypatch.setattr(motion_noise_module.MOTION_NOISE, "kernel_on_cpu", False)

    result = w.step(torch.tensor(d["action"])[None, None])
    ours, theirs = result.observations[0, 0].numpy(), d["obs"]

    def close(name, a, b, atol):
        np.testing.assert_allclose(
            np.asarray(a, np.float64), np.asarray(b, np.float64), rtol=0, atol=atol, err_msg=name
        )

    # the observation, field by field: [x, y, gx, gy, vx, vy, theta, r] + 20 x [hx, hy, hvx, hvy, hr, mask]
    close("obs robot position", ours[0:2], theirs[0:2], POS_ATOL)
    close("obs goal", ours[2:4], theirs[2:4], POS_ATOL)
    # compared mod 2 pi: their unicycle's theta is not wrapped until its first step
    theta_error = (float(ours[6]) - float(theirs[6]) + math.pi) % (2 * math.pi) - math.pi
    assert abs(theta_error) <= VEL_ATOL, f"obs theta: ours {ours[6]}, theirs {theirs[6]}"
    close("obs robot radius", ours[7], theirs[7], 0)
    slots, recorded_slots = ours[8:].reshape(20, 6), theirs[8:].reshape(20, 6)
    close("obs pedestrian positions", slots[:, 0:2], recorded_slots[:, 0:2], POS_ATOL)
    close("obs pedestrian velocities", slots[:, 2:4], recorded_slots[:, 2:4], VEL_ATOL)
    close("obs pedestrian radii and masks", slots[:, 4:6], recorded_slots[:, 4:6], 0)
    if unicycle:
        # KNOWN DIFFERENCE (docs/fidelity.md, "Golden transitions", the unicycle's reported velocity):
        # theirs reports v (cos, sin)(theta after the step), though it moved along the heading before
        # the step; ours reports the velocity it moved with. The positions agree (below); only obs[4:6] differs.
        v = float(d["post_robot_u"][0])
        theta_before, theta_after = float(d["pre_theta"]), float(d["post_theta"])
        close(
            "ours: unicycle velocity along the pre-step heading",
            ours[4:6],
            [v * math.cos(theta_before), v * math.sin(theta_before)],
            VEL_ATOL,
        )
        close(
            "theirs: unicycle velocity along the post-step heading",
            theirs[4:6],
            [v * math.cos(theta_after), v * math.sin(theta_after)],
            VEL_ATOL,
        )
        close("unicycle executed control", w.controls[0, 0].numpy(), d["post_robot_u"], VEL_ATOL)
    else:
        close("obs robot velocity", ours[4:6], theirs[4:6], VEL_ATOL)

    # the next state
    close("next robot position", w.positions[0, 0].numpy(), d["post_robot_pos"], POS_ATOL)
    close("next pedestrian positions", w.positions[0, 1:].numpy(), d["post_human_pos"], POS_ATOL)
    close("next pedestrian velocities", w.velocities[0, 1:].numpy(), d["post_human_vel"], VEL_ATOL)
    if not unicycle:
        close("next robot velocity", w.velocities[0, 0].numpy(), d["post_robot_u"], VEL_ATOL)

    # the reward and the outcome
    reward = result.rewards[0, 0].item()
    terminated, truncated = bool(result.terminated[0, 0]), bool(result.truncated[0, 0])
    success, collision = bool(result.episodes.success.any()), bool(result.episodes.collision.any())
    if not _their_timeout(i):
        close("reward", reward, d["reward"], VEL_ATOL)
        assert terminated | truncated == bool(d["done"]), "done"
        assert success == bool(d["success"]), "success"
        assert collision == bool(d["collision"]), "collision"
        assert truncated == bool(d["timeout"]), "timeout"
        return
    # KNOWN DIFFERENCE (docs/fidelity.md, "Golden transitions", the timeout at step 400): their timeout
    # is checked first -- the outcome is a timeout and the reward has no terminal or shaping term (the
    # unicycle's control penalties and the -0.0025 step penalty stay) even if the robot collides or
    # arrives; ours lets a collision or an arrival win, and the step keeps its terms.
    assert bool(d["done"]) and bool(d["timeout"]) and not d["success"] and not d["collision"], "their timeout rule"
    if collision:
        assert terminated and not truncated, "ours: a collision at the timeout step is a collision"
        close("ours: the collision term on top of theirs", reward - float(d["reward"]), -20.0 / CODE_DIVISOR, VEL_ATOL)
    else:
        assert truncated and not terminated and not success, "ours: a timeout"
        radii = w.radii[0].numpy()
        gaps = np.linalg.norm(d["post_human_pos"] - d["post_robot_pos"], axis=1) - radii[0] - radii[1:]
        assert gaps.min() >= 0.25, "the row's shaping term is the progress (no discomfort)"
        k_p = CODE_PROGRESS_WEIGHT[unicycle]
        progress = k_p * (
            np.linalg.norm(d["pre_robot_pos"] - d["pre_goal"]) - np.linalg.norm(d["post_robot_pos"] - d["pre_goal"])
        )
        bound = cfg.dt * cfg.robot.v_max * k_p
        close(
            "ours: the progress term on top of theirs",
            reward - float(d["reward"]),
            np.clip(progress, -bound, bound) / CODE_DIVISOR,
            VEL_ATOL,
        )
