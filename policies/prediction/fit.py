"""Fitting the learned predictor (:class:`~marl_crowd.policies.prediction.learned.PredictorNet`) to
samples, from whichever source they come (the simulator's rollouts, ``scripts/train_predictor.py``;
recorded people, :mod:`marl_crowd.real_crowds.prediction`)."""

from __future__ import annotations

import torch
from tqdm import tqdm

from marl_crowd.policies.prediction.learned import PredictorNet
from marl_crowd.policies.prediction.trajectories import PredictorSamples


def fit_predictor(
    net: PredictorNet, samples: PredictorSamples, iterations: int, batch_size: int, lr: float, seed: int
) -> float:
    """Adam with a cosine learning-rate decay on the mean-squared position error of minibatches drawn
    with ``seed``, the inputs standardised on ``samples`` first; returns the final full-data loss (m²)."""
    net.set_normalization(samples.own, samples.neighbours)
    gen = torch.Generator().manual_seed(seed)
    optimizer = torch.optim.Adam(net.parameters(), lr=lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, iterations)
    with tqdm(range(iterations), desc="fit", unit="it", leave=False) as bar:
        for i in bar:
            batch = torch.randint(0, len(samples), (batch_size,), generator=gen)
            loss = torch.nn.functional.mse_loss(
                net(samples.own[batch], samples.neighbours[batch]), samples.targets[batch]
            )
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            schedule.step()
            if i % 100 == 0:
                bar.set_postfix(loss=f"{loss.item():.5f}")
    with torch.no_grad():
        return torch.nn.functional.mse_loss(net(samples.own, samples.neighbours), samples.targets).item()
