"""Train robots and pedestrians through the PettingZoo view: CleanRL-style PPO, one shared policy per kind.

Every live agent of ``marl_crowd.parallel_env`` acts each step; the robots (``robot_*``) share one
Gaussian actor-critic, the external pedestrians (``pedestrian_*``) another -- the other pedestrians
are driven by their own model (here half the crowd is SFM; a learned checkpoint works the same
way). Each agent's transitions form its own trajectory (an agent that ends leaves ``agents``);
after ``--steps`` env steps, GAE on each trajectory and a few epochs of the clipped PPO loss per
policy. Only the parallel API is used, so any MARL library could take this file's place.

    python examples/pettingzoo_ppo.py --updates 20
"""

from __future__ import annotations

import argparse
from collections import defaultdict

import numpy as np
import torch
from torch import nn

import marl_crowd


class ActorCritic(nn.Module):
    """Gaussian policy (state-independent std) and value function over one agent kind's observation."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 64) -> None:
        super().__init__()
        self.actor = nn.Sequential(
            nn.Linear(obs_dim, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(), nn.Linear(hidden, act_dim)
        )
        self.critic = nn.Sequential(nn.Linear(obs_dim, hidden), nn.Tanh(), nn.Linear(hidden, 1))
        self.log_std = nn.Parameter(torch.full((act_dim,), -0.5))

    def distribution(self, obs: torch.Tensor) -> torch.distributions.Normal:
        return torch.distributions.Normal(self.actor(obs), self.log_std.exp())

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.critic(obs).squeeze(-1)


def kind(agent: str) -> str:
    """The policy an agent uses: ``"robot"`` or ``"pedestrian"``."""
    return agent.split("_")[0]


def collect(env, policies: dict[str, ActorCritic], obs: dict, steps: int, seed: int):
    """``steps`` parallel steps; returns (trajectories per agent episode, current observations)."""
    trajectories, live = [], defaultdict(list)  # live: agent -> transitions of its current episode
    for _ in range(steps):
        actions, stored = {}, {}
        with torch.no_grad():
            for agent in env.agents:
                o = torch.as_tensor(obs[agent])
                dist = policies[kind(agent)].distribution(o)
                a = dist.sample()
                stored[agent] = (o, a, dist.log_prob(a).sum(), policies[kind(agent)].value(o))
                space = env.action_space(agent)
                actions[agent] = np.clip(a.numpy(), space.low, space.high)
        obs, rewards, terminations, truncations, _ = env.step(actions)
        for agent, (o, a, logp, value) in stored.items():
            done = terminations[agent] or truncations[agent]
            live[agent].append((o, a, logp, value, rewards[agent], done))
            if done:
                trajectories.append((kind(agent), live.pop(agent), 0.0))
        if not env.agents:
            obs, _ = env.reset(seed=seed)
            seed += 1
    with torch.no_grad():  # episodes cut by the end of the rollout are bootstrapped with their value
        trajectories += [(kind(a), t, policies[kind(a)].value(torch.as_tensor(obs[a])).item()) for a, t in live.items()]
    return trajectories, obs, seed


def advantages(trajectory, last_value: float, gamma: float, lam: float) -> tuple[torch.Tensor, torch.Tensor]:
    """GAE advantages and returns of one agent's trajectory."""
    values = [t[3].item() for t in trajectory] + [last_value]
    advantage, out = 0.0, []
    for i in reversed(range(len(trajectory))):
        delta = trajectory[i][4] + gamma * values[i + 1] - values[i]
        advantage = delta + gamma * lam * advantage
        out.append(advantage)
    adv = torch.tensor(out[::-1], dtype=torch.float32)
    return adv, adv + torch.tensor(values[:-1])


def update(policy: ActorCritic, optimizer, batch, epochs: int = 4, minibatch: int = 256, clip: float = 0.2) -> float:
    """Clipped PPO epochs over ``batch`` (obs, actions, old log-probs, advantages, returns); the last loss."""
    obs, actions, old_logp, adv, returns = batch
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    loss = torch.zeros(())
    for _ in range(epochs):
        for index in torch.randperm(len(obs)).split(minibatch):
            dist = policy.distribution(obs[index])
            ratio = (dist.log_prob(actions[index]).sum(-1) - old_logp[index]).exp()
            surrogate = torch.min(ratio * adv[index], ratio.clamp(1 - clip, 1 + clip) * adv[index])
            loss = -surrogate.mean() + 0.5 * (policy.value(obs[index]) - returns[index]).pow(2).mean()
            optimizer.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
            optimizer.step()
    return loss.item()


def main(argv: list[str] | None = None) -> dict[str, ActorCritic]:
    """Train and return the two shared policies."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--updates", type=int, default=20)
    parser.add_argument("--steps", type=int, default=512, help="parallel env steps per update")
    parser.add_argument("--num-robots", type=int, default=2)
    parser.add_argument("--num-pedestrians", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    torch.manual_seed(args.seed)
    env = marl_crowd.parallel_env(
        num_robots=args.num_robots,
        num_pedestrians=args.num_pedestrians,
        pedestrian_policy={"external": 0.5, "sfm": 0.5},
        pedestrians_react_to_robots=True,
        max_steps=200,
    )
    obs, _ = env.reset(seed=args.seed)
    seed = args.seed + 1
    examples = {kind(a): a for a in env.possible_agents}
    policies = {
        k: ActorCritic(env.observation_space(a).shape[0], env.action_space(a).shape[0]) for k, a in examples.items()
    }
    optimizers = {k: torch.optim.Adam(p.parameters(), lr=3e-4) for k, p in policies.items()}
    for step in range(args.updates):
        trajectories, obs, seed = collect(env, policies, obs, args.steps, seed)
        report = []
        for name, policy in policies.items():
            mine = [(t, last) for k, t, last in trajectories if k == name]
            parts = [advantages(t, last, 0.99, 0.95) for t, last in mine]
            batch = (
                torch.stack([x[0] for t, _ in mine for x in t]),
                torch.stack([x[1] for t, _ in mine for x in t]),
                torch.stack([x[2] for t, _ in mine for x in t]),
                torch.cat([p[0] for p in parts]),
                torch.cat([p[1] for p in parts]),
            )
            loss = update(policy, optimizers[name], batch)
            reward = np.mean([x[4] for t, _ in mine for x in t])
            report.append(f"{name}: {len(batch[0])} samples, mean reward {reward:+.3f}, loss {loss:.3f}")
        print(f"update {step}: " + "; ".join(report))
    return policies


if __name__ == "__main__":
    main()
