"""The rsl-rl view's logs: rates in percent, and no NaN from steps in which nothing ended."""

import torch

import marl_crowd


def test_episode_logs_are_percent_and_absent_when_no_episode_ended():
    env = marl_crowd.vec_env(4, max_steps=3, num_pedestrians=2)
    zeros = torch.zeros(4, 2)
    for _ in range(2):  # standing still, nothing ends before the timeout
        _, _, dones, extras = env.step(zeros)
        assert not dones.any() and not any(key.startswith("/episode/") for key in extras["log"])
    _, _, dones, extras = env.step(zeros)
    log = extras["log"]
    assert dones.all() and log["/episode/timeout_rate"].tolist() == [100.0] * 4
    assert log["/episode/success_rate"].tolist() == [0.0] * 4
    assert all(torch.isfinite(value).all() for value in log.values())
