"""CrowdNav++-style attention actor-critic (Liu et al. 2023, ``Shuijing725/CrowdNav_Prediction_AttnGraph``).

From the robot observation (N, 8 + 6K) the model builds

* one **robot token** (N, 5): ``goal - p``, ``v``, ``R_r``; with ``heading_features`` also the
  goal in the heading frame, ``cos theta``, ``sin theta`` (N, 9);
* K **human tokens** (N, K, 2 (H + 1) + 3): each observed agent's current and H predicted
  positions relative to the robot (their ``spatial_edges``), its velocity and radius. The
  predictions come from the model's predictor (:mod:`marl_crowd.policies.prediction`): constant velocity
  (``crowdnav_cv``) or the learned one (``crowdnav_inferred``, frozen weights inside the model).

and encodes them as theirs does: an MLP embedding of each human token, **human-human**
multi-head self-attention over the observed slots, an MLP, then **robot-human** attention (a
query from the robot embedding, keys from the humans, scaled dot product, softmax over the
observed slots), whose weighted sum of the human embeddings joins the robot embedding as the
input of rsl-rl's MLP head. Empty slots (mask 0) are masked out of both attentions -- their values
never reach the output -- and with no agent in view the human part is zero.

Their GRU (``EndRNN``) is left out: the predictor needs no history (the slots are re-sorted by
distance each step, see :mod:`marl_crowd.policies.prediction.learned`) and the observation holds every
velocity, so the model is feed-forward and the exported policy has no memory to reset. Their sizes
(attention 512, 8 heads, embeddings 64-256) are scaled down to ``embed_dim`` (default 64) and
``num_heads`` (4) for CPU batches of thousands of robots.

Token normalisation: with ``obs_normalization`` each token kind has its own running mean / std
(rsl-rl's ``EmpiricalNormalization``), the human one updated from observed slots only.
"""

from __future__ import annotations

import math
from typing import Any, cast

import torch
from rsl_rl.models import MLPModel
from rsl_rl.modules import EmpiricalNormalization
from tensordict import TensorDict
from torch import Tensor, nn

from marl_crowd.policies.observation import ObservationLayout, RobotObservation, split_observation
from marl_crowd.policies.prediction import build_predictor

ROBOT_TOKEN_DIM, HEADING_TOKEN_DIM = 5, 4


class CrowdNavModel(MLPModel):
    """rsl-rl model (actor with ``distribution_cfg``, or critic) over robot and human tokens.

    ``predictor``: a :func:`marl_crowd.policies.prediction.build_predictor` config; ``embed_dim``: width of
    the embeddings and attentions; ``num_heads``: heads of the human-human attention.
    """

    def __init__(
        self,
        obs: TensorDict,
        obs_groups: dict[str, list[str]],
        obs_set: str,
        output_dim: int,
        layout: dict,
        predictor: dict[str, Any],
        embed_dim: int = 64,
        num_heads: int = 4,
        relative_features: bool = True,
        heading_features: bool = False,
        obs_normalization: bool = False,
        geometry_group: str = "policy",
        **mlp_kwargs: Any,
    ) -> None:
        if not relative_features:
            raise ValueError(
                "CrowdNavModel's tokens are relative to the robot by construction; "
                "relative_features=False is not an option of it"
            )
        if not (
            isinstance(embed_dim, int)
            and isinstance(num_heads, int)
            and num_heads >= 1
            and embed_dim >= 1
            and embed_dim % num_heads == 0
        ):
            raise ValueError(
                f"embed_dim must be a positive multiple of num_heads >= 1, got embed_dim={embed_dim!r}, "
                f"num_heads={num_heads!r}"
            )
        self.layout, self.embed_dim, self.heading_features = dict(layout), embed_dim, heading_features
        self.observation_size = ObservationLayout.from_dict(layout).size
        self.geometry_group = geometry_group
        super().__init__(obs, obs_groups, obs_set, output_dim, obs_normalization=False, **mlp_kwargs)
        self.obs_normalization = obs_normalization
        self.predictor = build_predictor(predictor)
        if self.predictor.needs_world_frame and self.layout["frame"] != "world":
            raise ValueError(
                "the learned predictor reads world-frame observations (observation_frame='world'), "
                f"the layout's frame is {self.layout['frame']!r}"
            )
        robot_dim = ROBOT_TOKEN_DIM + (HEADING_TOKEN_DIM if heading_features else 0)
        human_dim = 2 * (self.predictor.horizon + 1) + 3
        normalizer = lambda dim: EmpiricalNormalization(dim) if obs_normalization else nn.Identity()  # noqa: E731
        self.robot_normalizer, self.human_normalizer = normalizer(robot_dim), normalizer(human_dim)
        self.robot_embedding = nn.Sequential(nn.Linear(robot_dim, embed_dim), nn.ReLU())
        self.human_embedding = nn.Sequential(
            nn.Linear(human_dim, embed_dim), nn.ReLU(), nn.Linear(embed_dim, embed_dim), nn.ReLU()
        )
        self.human_attention = nn.MultiheadAttention(embed_dim, num_heads, batch_first=True)
        self.human_output = nn.Sequential(nn.Linear(embed_dim, embed_dim), nn.ReLU())
        self.query, self.key = nn.Linear(embed_dim, embed_dim), nn.Linear(embed_dim, embed_dim)

    def _get_latent_dim(self) -> int:
        return 2 * self.embed_dim  # [robot embedding, attended humans]

    # -- tokens ---------------------------------------------------------------------------------

    def _parts(self, obs: TensorDict) -> RobotObservation:
        return split_observation(obs[self.geometry_group][..., : self.observation_size], self.layout)

    def tokens(self, parts: RobotObservation) -> tuple[Tensor, Tensor]:
        """Robot tokens (N, 5 or 9) and human tokens (N, K, 2 (H + 1) + 3), unnormalised."""
        position = parts.position
        to_goal = parts.goal - position
        robot = [to_goal, parts.velocity, parts.radius.unsqueeze(-1)]
        if self.heading_features:
            cos, sin = torch.cos(parts.heading), torch.sin(parts.heading)
            ahead = torch.stack(
                [cos * to_goal[..., 0] + sin * to_goal[..., 1], -sin * to_goal[..., 0] + cos * to_goal[..., 1]], dim=-1
            )
            robot += [ahead, cos.unsqueeze(-1), sin.unsqueeze(-1)]
        with torch.no_grad():  # a fixed map of the observation (the learned one frozen): no graph to keep
            future = self.predictor(parts)  # (N, K, H, 2)
        track = torch.cat([parts.obstacle_pos.unsqueeze(-2), future], dim=-2) - position[..., None, None, :]
        humans = torch.cat([track.flatten(-2), parts.obstacle_vel, parts.obstacle_radius.unsqueeze(-1)], dim=-1)
        return torch.cat(robot, dim=-1), humans

    # -- encoder --------------------------------------------------------------------------------

    def encode(self, robot: Tensor, humans: Tensor, mask: Tensor) -> Tensor:
        """(N, 2 embed_dim) latent from normalised robot (N, Dr) and human (N, K, Dh) tokens and
        the slot mask (N, K) bool."""
        seen = mask.any(-1, keepdim=True)  # (N, 1)
        # with no slot observed, slot 0 stands in so that no softmax runs over nothing; the result is dropped below
        keys = mask | (~seen & (torch.arange(mask.shape[-1], device=mask.device) == 0))
        r = self.robot_embedding(robot)
        h = self.human_embedding(humans)
        h, _ = self.human_attention(h, h, h, key_padding_mask=~keys, need_weights=False)
        h = self.human_output(h)
        scores = (self.query(r).unsqueeze(-2) * self.key(h)).sum(-1) / math.sqrt(self.embed_dim)  # (N, K)
        weights = torch.softmax(scores.masked_fill(~keys, float("-inf")), dim=-1)
        attended = (weights.unsqueeze(-1) * h).sum(-2)
        return torch.cat([r, torch.where(seen, attended, torch.zeros_like(attended))], dim=-1)

    # -- rsl-rl model interface -----------------------------------------------------------------

    def get_latent(self, obs: TensorDict, masks: Tensor | None = None, hidden_state=None) -> Tensor:
        parts = self._parts(obs)
        robot, humans = self.tokens(parts)
        return self.encode(self.robot_normalizer(robot), self.human_normalizer(humans), parts.obstacle_mask)

    def update_normalization(self, obs: TensorDict) -> None:
        if self.obs_normalization:
            parts = self._parts(obs)
            robot, humans = self.tokens(parts)
            # with obs_normalization the normalisers are EmpiricalNormalization, not nn.Identity
            cast(EmpiricalNormalization, self.robot_normalizer).update(robot)
            if bool(parts.obstacle_mask.any()):
                cast(EmpiricalNormalization, self.human_normalizer).update(humans[parts.obstacle_mask])
