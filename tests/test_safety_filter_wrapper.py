"""The post-hoc safety filter ("<controller>+sf"): around any controller, never worse than without."""

import os

import pytest
import torch

import marl_crowd
from marl_crowd.evaluation import evaluate
from marl_crowd.policies.observation import split_observation
from marl_crowd.policies.robots import Controller, SafetyFiltered, register_controller
from marl_crowd.safety import constant_velocity_gmm


class RandomControls(Controller):
    """Uniform random controls inside the input set (0.9 of the limits), seeded."""

    def __init__(self, context, seed=0):
        self.limits = torch.tensor(
            [
                context.robot.v_max,
                context.robot.v_max if context.robot.model == "single_integrator" else context.robot.omega_max,
            ]
        )
        self.generator = torch.Generator().manual_seed(seed)

    def __call__(self, observations):
        u = (torch.rand(observations.shape[0], 2, generator=self.generator) * 2 - 1) * self.limits
        if len(self.limits) and self.limits[0] == self.limits[1]:  # single integrator: inside the speed disc
            u = u / u.norm(dim=-1, keepdim=True).clamp_min(1.0) * 0.9
        return 0.9 * u


def barrier_violation(filtered: SafetyFiltered, observations, controls):
    """Max over the barrier rows of (G u - h)+, per robot, with the filter's own rows."""
    parts = split_observation(observations, filtered.layout)
    k = parts.obstacle_mask.shape[1]
    beta = (filtered.beta / parts.obstacle_mask.sum(1, keepdim=True).clamp_min(1)).expand(-1, k)
    gmm = constant_velocity_gmm(parts.obstacle_vel, filtered.gmm.weights, filtered.gmm.stds, filtered.gmm.lateral_ratio)
    _, info = filtered.filter(
        parts.state,
        parts.obstacle_pos,
        parts.obstacle_radius,
        parts.obstacle_mask,
        gmm,
        controls,
        beta,
        torch.zeros_like(beta),
    )
    G, h = info.G[:, info.hard_rows :], info.h[:, info.hard_rows :]
    return (torch.einsum("bmi,bi->bm", G.double(), controls.double()) - h.double()).clamp_min(0).amax(-1)


@pytest.mark.parametrize("model", ["single_integrator", "unicycle"])
@pytest.mark.parametrize("risk", ["cvar", "deterministic"])
def test_the_filter_never_makes_a_violation_worse(model, risk):
    register_controller("random_controls", RandomControls, overwrite=True)
    try:
        world = marl_crowd.make_world(256, seed=3, robot_model=model, num_obstacles=3)
        filtered = marl_crowd.make_controller("random_controls+sf", world, risk=risk)
        obs = world.reset()
        before, after = [], []
        for _ in range(80):  # real crowd scenes, some crowded ones among them
            flat = obs.reshape(-1, obs.shape[-1])
            u_safe = filtered(flat)
            u_nom = filtered.safety_pass.u_nom
            assert torch.equal(filtered.safety_pass.u_safe, u_safe)
            before.append(barrier_violation(filtered, flat, u_nom))
            after.append(barrier_violation(filtered, flat, u_safe))
            result = world.step(u_safe.reshape(256, 1, 2))
            obs = world.reset(result.world_done) if result.world_done.any() else result.observations
        before, after = torch.cat(before), torch.cat(after)
        assert (before > 1e-3).sum() >= 5  # the random controls do break constraints
        assert (after - before).max() <= 1e-6 and (after < before - 1e-3).sum() >= 5
    finally:
        marl_crowd.CONTROLLERS.pop("random_controls")


def test_goal_seeking_with_a_filter_is_the_cbf_qp():
    world = marl_crowd.make_world(64, seed=0, num_pedestrians=10)
    obs = world.reset().reshape(64, -1)
    cbf = marl_crowd.make_controller("cbf_qp", world)(obs)
    wrapped = marl_crowd.make_controller("goal_seeking+sf", world, risk="deterministic")
    assert torch.equal(wrapped(obs), cbf)
    run = evaluate("goal_seeking+sf", seeds=1, episodes=4, num_pedestrians=3)["summary"]
    assert run["mean_beta"]["mean"] == pytest.approx(0.1)  # the filter's statistics reach the protocol
    with pytest.raises(ValueError, match="risk must be one of"):
        marl_crowd.make_controller("goal_seeking+sf", world, risk="maybe")
    with pytest.raises(ValueError, match=r"not ending in \.pt or \+sf"):
        register_controller("mine+sf", RandomControls)


def test_a_trained_policy_with_a_filter(tmp_path, command):
    run_dir = str(tmp_path / "run")
    command("train").main(
        [
            "--run-dir",
            run_dir,
            "--method",
            "ppo",
            "--num-envs",
            "16",
            "--iterations",
            "1",
            "--steps-per-env",
            "4",
            "--num-mini-batches",
            "1",
            "--hidden-dims",
            "16",
        ]
    )
    path = os.path.join(run_dir, "policy.pt")
    world = marl_crowd.make_world(8, seed=0, num_pedestrians=5)
    obs = world.reset().reshape(8, -1)
    raw = marl_crowd.make_controller(path, world)(obs)
    filtered = marl_crowd.make_controller(path + "+sf", world, beta=0.2)
    u_safe = filtered(obs)
    assert torch.equal(filtered.safety_pass.u_nom, raw) and u_safe.shape == (8, 2)
    result = evaluate(path + "+sf", seeds=1, episodes=4, num_pedestrians=3)
    assert result["summary"]["mean_beta"]["mean"] == pytest.approx(0.1)  # default beta of the filter
