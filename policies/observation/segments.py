"""What a robot perceives of the static geometry: the nearest points on the segments, and a range scan.

Both are measured from the robot's centre (the disc's, not the unicycle's look-ahead point) in world
coordinates; :func:`~marl_crowd.policies.observation.robot_observations` puts them in the
observation's frame. Segments are :mod:`marl_crowd.policies.segments`'s ``(B, S, 2, 2)`` metres with
a ``(B, S)`` bool mask of the real ones.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from marl_crowd.policies.segments import segment_distances


def nearest_segment_points(
    points: Tensor, segments: Tensor | None, mask: Tensor | None, k: int, radius: float
) -> tuple[Tensor, Tensor]:
    """The ``k`` nearest of the per-segment nearest points within ``radius`` of each point.

    Every real segment gives one point, its point nearest to the observer (so a box corner nearest
    to both of its segments appears twice: the barrier rows it gives coincide, which the QP takes);
    the ``k`` nearest of them whose distance is at most ``radius`` fill the slots nearest first,
    equally near ones in segment order, and the rest are empty.

    Args:
        points: (B, A, 2) metres, the observers.
        segments: (B, S, 2, 2) metres, or None for no geometry. mask: (B, S) bool, the real ones.
        k: slots per observer (>= 1). radius: sensing radius, metres.
    Returns:
        ``nearest`` (B, A, k, 2) metres (0 in empty slots) and ``valid`` (B, A, k) bool.
    """
    B, A, _ = points.shape
    nearest = points.new_zeros(B, A, k, 2)
    valid = torch.zeros(B, A, k, dtype=torch.bool, device=points.device)
    if segments is None or mask is None or segments.shape[1] == 0:
        return nearest, valid
    distances, on_segments = segment_distances(points, segments, mask)
    distances = distances.masked_fill(~(distances <= radius), math.inf)
    # stable: exact ties are common (a corner shared by two segments), and their order must be fixed
    order = torch.sort(distances, dim=-1, stable=True).indices[..., :k]
    taken = order.shape[-1]  # fewer segments than slots: the rest stay empty
    valid[..., :taken] = torch.isfinite(torch.take_along_dim(distances, order, dim=-1))
    chosen = torch.take_along_dim(on_segments, order.unsqueeze(-1), dim=2)
    nearest[..., :taken, :] = chosen * valid[..., :taken, None].to(points.dtype)
    return nearest, valid


def beam_directions(headings: Tensor, beams: int, relative: bool) -> Tensor:
    """(B, A, beams, 2) unit vectors of the scan's beams: beam ``j`` at ``2 pi j / beams`` rad from
    the observer's heading (``relative``) or from the world's x axis; ``headings`` (B, A) rad."""
    step = torch.arange(beams, dtype=headings.dtype, device=headings.device) * (2 * math.pi / beams)
    angles = step + (headings.unsqueeze(-1) if relative else torch.zeros_like(headings).unsqueeze(-1))
    return torch.stack((torch.cos(angles), torch.sin(angles)), dim=-1)


def range_scan(
    points: Tensor, directions: Tensor, segments: Tensor | None, mask: Tensor | None, radius: float
) -> Tensor:
    """(B, A, beams) metres: along each beam from each point, the distance to the first segment it
    meets, ``radius`` where it meets none within ``radius`` (a segment parallel to a beam is not
    met by it).

    Args:
        points: (B, A, 2) metres. directions: (B, A, beams, 2) unit vectors (:func:`beam_directions`).
        segments: (B, S, 2, 2) metres or None. mask: (B, S) bool. radius: metres, the range's cap.
    """
    capped = torch.full(directions.shape[:-1], float(radius), dtype=points.dtype, device=points.device)
    if segments is None or mask is None or segments.shape[1] == 0:
        return capped
    # p + r d = a + t e  <=>  r (d x e) = w x e,  t (d x e) = w x d,  with w = a - p, e = b - a
    a, e = segments[:, None, None, :, 0], segments[:, None, None, :, 1] - segments[:, None, None, :, 0]  # (B,1,1,S,2)
    w = a - points[:, :, None, None, :]  # (B, A, 1, S, 2)
    d = directions.unsqueeze(-2)  # (B, A, beams, 1, 2)
    denominator = d[..., 0] * e[..., 1] - d[..., 1] * e[..., 0]
    along = (w[..., 0] * e[..., 1] - w[..., 1] * e[..., 0]) / denominator
    across = (w[..., 0] * d[..., 1] - w[..., 1] * d[..., 0]) / denominator
    hit = (denominator != 0) & (along >= 0) & (across >= 0) & (across <= 1) & mask[:, None, None, :]
    return torch.minimum(along.masked_fill(~hit, math.inf).amin(dim=-1), capped)
