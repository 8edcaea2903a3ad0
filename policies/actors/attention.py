"""The proposed actor over K > 1 pedestrians: an attention encoder over the obstacle slots feeds
the CVaR-BF-QP's per-pedestrian heads (beta_i, Delta R_i).

An MLP over the flat observation sees slot j's pedestrian through weights of its own, so it treats
"the 3rd nearest" differently from "the 4th" and cannot share what it learns about one pedestrian
with the others. Here every slot goes through the same networks (after CrowdNav++'s robot-human
attention, Liu et al. 2023, much smaller):

* embeddings: the robot's ``e_r = MLP_r(robot features)`` and each slot's ``e_j = MLP_o(slot
  features)`` (one network for all slots; the slot features are relative to the robot);
* robot-query attention over the observed slots: ``w = softmax_j(q(e_r) . k(e_j) / sqrt(d))`` with
  empty slots left out, context ``c = sum_j w_j v(e_j)`` (zero when no slot is observed);
* heads: ``u_nom`` from ``[e_r, c]`` (an MLP of the run's ``hidden_dims``); per slot, ``(beta
  logit, Delta R logit)`` from ``[e_j, e_r, c]`` by one network shared over the slots (two hidden
  layers of width ``d``, since it runs K times per robot).

``d = embed_dim`` (default 32) is the width of the embeddings and the attention.

So the actor is permutation-equivariant over the slots (permuting the slots permutes beta_i and
Delta R_i, leaves u_nom unchanged) and blind to what an empty slot holds: empty slots take no part
in the attention, the normaliser (statistics of the observed slots only, shared by all slots) or
the risk budget (:class:`~marl_crowd.policies.actors.cvar_barrier.CVaRBarrierActor` with
``ignore_empty_slots``: ``beta_i`` softmax over the observed slots, sum beta_i <= beta_max, and
``beta = Delta R = 0`` for empty ones). Both modes of the layer work as for the MLP actor; in
``latent`` mode PPO's Gaussian has one learned std per slot, the only part that is not shared.
"""

from __future__ import annotations

import math
from typing import cast

import torch
from rsl_rl.modules import MLP, EmpiricalNormalization
from tensordict import TensorDict
from torch import Tensor, nn

from marl_crowd.policies.actors.cvar_barrier import CVaRBarrierActor
from marl_crowd.policies.geometry import rotate
from marl_crowd.policies.observation import ObservationLayout, RobotObservation, split_observation


def robot_features(parts: RobotObservation, relative: bool, heading: bool) -> Tensor:
    """(N, F_r): ``[x, y, x_g, y_g, v_x, v_y, theta, R_r]``, then with ``relative`` ``goal - p`` and
    with ``heading`` the goal offset in the heading frame, ``cos theta``, ``sin theta``."""
    to_goal = parts.goal - parts.position
    features = [parts.position, parts.goal, parts.velocity, parts.heading.unsqueeze(-1), parts.radius.unsqueeze(-1)]
    if relative:
        features.append(to_goal)
    if heading:
        features += [
            _to_heading_frame(to_goal, parts.heading),
            parts.heading.cos().unsqueeze(-1),
            parts.heading.sin().unsqueeze(-1),
        ]
    return torch.cat(features, dim=-1)


def slot_features(parts: RobotObservation, heading: bool) -> Tensor:
    """(N, K, F_s) per slot: ``p_o - p``, ``v_o``, ``v_o - v`` (m, m/s), ``R_o``, clearance
    ``||p_o - p|| - R_r - R_o`` (m), and with ``heading`` ``p_o - p`` in the heading frame."""
    offset = parts.obstacle_pos - parts.position.unsqueeze(1)
    clearance = offset.norm(dim=-1) - parts.radius.unsqueeze(1) - parts.obstacle_radius
    features = [
        offset,
        parts.obstacle_vel,
        parts.obstacle_vel - parts.velocity.unsqueeze(1),
        parts.obstacle_radius.unsqueeze(-1),
        clearance.unsqueeze(-1),
    ]
    if heading:
        features.append(_to_heading_frame(offset, parts.heading.unsqueeze(1)))
    return torch.cat(features, dim=-1)


def _to_heading_frame(vector: Tensor, theta: Tensor) -> Tensor:
    """``vector (..., 2)`` rotated by ``-theta`` (rad, broadcast over ``vector[..., 0]``)."""
    return rotate(vector, theta.cos(), -theta.sin())


class SlotAttentionNetwork(nn.Module):
    """Observations (N, D) -> raw heads (N, 2 + 2K) ``[u_nom (2), beta logits (K), Delta R logits (K)]``
    through robot-query attention over the K obstacle slots (module docstring)."""

    query: nn.Linear  # built in one unpacked generator, which the type checker cannot follow
    key: nn.Linear
    value: nn.Linear

    def __init__(
        self,
        layout: dict,
        hidden_dims: tuple[int, ...] | list[int],
        activation: str = "elu",
        embed_dim: int = 32,
        obs_normalization: bool = False,
        relative_features: bool = True,
        heading_features: bool = False,
    ) -> None:
        super().__init__()
        if not (isinstance(embed_dim, int) and embed_dim >= 1):
            raise ValueError(f"embed_dim must be an integer >= 1, got {embed_dim!r}")
        self.layout, self.relative, self.heading = dict(layout), relative_features, heading_features
        probe = split_observation(torch.zeros(1, self._size()), self.layout)
        robot_dim = robot_features(probe, relative_features, heading_features).shape[-1]
        slot_dim = slot_features(probe, heading_features).shape[-1]
        norm = EmpiricalNormalization if obs_normalization else (lambda dim: nn.Identity())
        self.obs_normalization = obs_normalization
        self.robot_norm, self.slot_norm = norm(robot_dim), norm(slot_dim)
        self.robot_embed = MLP(robot_dim, embed_dim, [embed_dim], activation, last_activation=activation)
        self.slot_embed = MLP(slot_dim, embed_dim, [embed_dim], activation, last_activation=activation)
        self.query, self.key, self.value = (nn.Linear(embed_dim, embed_dim) for _ in range(3))
        self.control_head = MLP(2 * embed_dim, 2, hidden_dims, activation)
        # run once per slot, so kept at the embedding's width (K times the work of a robot-level layer)
        self.slot_head = MLP(3 * embed_dim, 2, [embed_dim, embed_dim], activation)
        self.scale = 1.0 / math.sqrt(embed_dim)

    def _size(self) -> int:
        return ObservationLayout.from_dict(self.layout).size

    def _inputs(self, observations: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        parts = split_observation(observations[..., : self._size()], self.layout)
        return (
            robot_features(parts, self.relative, self.heading),
            slot_features(parts, self.heading),
            parts.obstacle_mask,
        )

    def attention(self, robot: Tensor, slots: Tensor, mask: Tensor) -> Tensor:
        """Weights (N, K) of the robot's query over the observed slots (0 on empty slots, rows of
        all-empty slots all 0), from embeddings robot (N, d), slots (N, K, d) and mask (N, K)."""
        scores = (self.query(robot).unsqueeze(1) * self.key(slots)).sum(-1) * self.scale
        scores = scores.masked_fill(~mask, float("-inf")).masked_fill(~mask.any(1, keepdim=True), 0.0)
        return torch.softmax(scores, dim=1) * mask

    def forward(self, observations: Tensor) -> Tensor:
        robot, slots, mask = self._inputs(observations)
        slots = torch.where(mask.unsqueeze(-1), self.slot_norm(slots), 0.0)  # what an empty slot holds is unseen
        own, each = self.robot_embed(self.robot_norm(robot)), self.slot_embed(slots)  # (N, d), (N, K, d)
        context = (self.attention(own, each, mask).unsqueeze(-1) * self.value(each)).sum(1)
        pooled = torch.cat([own, context], dim=-1)  # (N, 2d)
        per_slot = self.slot_head(torch.cat([each, pooled.unsqueeze(1).expand(-1, each.shape[1], -1)], dim=-1))
        return torch.cat([self.control_head(pooled), per_slot[..., 0], per_slot[..., 1]], dim=-1)

    def update_normalization(self, observations: Tensor) -> None:
        """Update the robot normaliser with every robot, the slot normaliser with the observed slots."""
        if not self.obs_normalization:
            return
        robot, slots, mask = self._inputs(observations)
        # with obs_normalization the normalisers are EmpiricalNormalization, not nn.Identity
        cast(EmpiricalNormalization, self.robot_norm).update(robot)
        if bool(mask.any()):
            cast(EmpiricalNormalization, self.slot_norm).update(slots[mask])


class CVaRAttentionActor(CVaRBarrierActor):
    """:class:`CVaRBarrierActor` whose heads come from a :class:`SlotAttentionNetwork` (``self.mlp``)
    rather than an MLP over the flat observation; ``embed_dim`` is the attention's width."""

    ignore_empty_slots = True

    def __init__(
        self,
        obs: TensorDict,
        obs_groups: dict[str, list[str]],
        obs_set: str,
        output_dim: int,
        layout: dict,
        embed_dim: int = 32,
        obs_normalization: bool = False,
        **kwargs,
    ) -> None:
        # the network normalises robot and slot features itself (one shared normaliser for the slots)
        super().__init__(obs, obs_groups, obs_set, output_dim, layout, obs_normalization=False, **kwargs)
        self.mlp = SlotAttentionNetwork(
            self.layout,
            kwargs.get("hidden_dims", (256, 256, 256)),
            kwargs.get("activation", "elu"),
            embed_dim,
            obs_normalization,
            self.relative_features,
            self.heading_features,
        )

    def get_latent(self, obs: TensorDict, masks: Tensor | None = None, hidden_state=None) -> Tensor:
        return obs[self.geometry_group]

    def update_normalization(self, obs: TensorDict) -> None:
        self.mlp.update_normalization(obs[self.geometry_group])
