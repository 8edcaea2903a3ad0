"""Trajectory prediction on ETH/UCY: the benchmark's windows, constant velocity's ADE/FDE, and the
motion GMM fitted to real people, scene by scene with the leave-one-out protocol.

The protocol of the prediction literature (Alahi et al. 2016, Gupta et al. 2018): every window of
``observed + predicted`` = 8 + 12 consecutive frames (3.2 s seen, 4.8 s predicted at 2.5 Hz) in
which a pedestrian is recorded throughout, stride one frame; ADE is the mean over the 12 predicted
frames of the distance to the truth, FDE the distance at the last, both averaged over the windows
of the test scene. Constant velocity extrapolates the last observed displacement. The GMM is
fitted (:func:`marl_crowd.policies.prediction.gmm_fit.fit_motion_gmm`) to the velocity pairs
(v_t, v_t+1) of consecutive frames of the four training scenes and scored by the mean
log-likelihood of the held-out scene's pairs, beside the paper's GMM on the same pairs.

The learned predictor (:class:`~marl_crowd.policies.prediction.learned.PredictorNet`, the
"inferred" CrowdNav++ predictor) is fitted the same way, on the windows of the four other scenes
(:func:`scene_samples`): it reads what it reads in the world -- the pedestrian's position and
velocity at the last observed frame (the last displacement over 0.4 s) and its nearest neighbours
then -- and predicts the 12 frames, constant velocity plus its learned correction. It sees one
frame, not the eight (the world's predictor has no history); the published predictors see eight.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from marl_crowd.policies.prediction.constant_velocity import constant_velocity as extrapolate
from marl_crowd.policies.prediction.fit import fit_predictor
from marl_crowd.policies.prediction.gmm_fit import fit_motion_gmm, mean_log_likelihood
from marl_crowd.policies.prediction.inputs import nearest_candidates
from marl_crowd.policies.prediction.learned import PredictorNet, PredictorSpec
from marl_crowd.policies.prediction.trajectories import PredictorSamples, angle_between
from marl_crowd.real_crowds.eth_ucy import OBSERVATION_PERIOD, SCENES, Recording, Scene, load_scene

OBSERVED, PREDICTED = 8, 12

#: Best-of-20 and Linear ADE / FDE (m) of Gupta et al., "Social GAN", CVPR 2018, Table 1 (8 -> 12
#: frames, leave-one-out): the figures a predictor on these scenes is compared with.
PUBLISHED: dict[str, dict[str, tuple[float, float]]] = {
    "Linear (Gupta et al. 2018)": {
        "eth": (1.33, 2.94),
        "hotel": (0.39, 0.72),
        "univ": (0.82, 1.59),
        "zara1": (0.62, 1.21),
        "zara2": (0.77, 1.48),
    },
    "Social GAN, best of 20 (Gupta et al. 2018)": {
        "eth": (0.81, 1.52),
        "hotel": (0.72, 1.61),
        "univ": (0.60, 1.26),
        "zara1": (0.34, 0.69),
        "zara2": (0.42, 0.84),
    },
}


def consecutive_runs(scene: Scene) -> list[np.ndarray]:
    """Each walk of ``scene`` cut where a frame is missing: (T, 2) m positions of consecutive
    frames (0.4 s apart), so that windows and velocity pairs never bridge a gap."""
    runs = []
    for recording in scene.recordings:
        for trajectory in recording.trajectories:
            gaps = np.flatnonzero(np.diff(trajectory.times) > 1.5 * OBSERVATION_PERIOD) + 1
            runs.extend(np.split(trajectory.positions, gaps))
    return runs


def windows(scene: Scene, observed: int = OBSERVED, predicted: int = PREDICTED) -> tuple[np.ndarray, np.ndarray]:
    """Every window of a pedestrian recorded ``observed + predicted`` consecutive frames: the
    observed part (W, observed, 2) m and the future (W, predicted, 2) m; a run of T consecutive
    frames gives T - observed - predicted + 1 windows."""
    length = observed + predicted
    parts = [
        np.lib.stride_tricks.sliding_window_view(run, length, axis=0).transpose(0, 2, 1)
        for run in consecutive_runs(scene)
        if len(run) >= length
    ]
    if not parts:
        raise ValueError(f"scene {scene.name!r} has no walk of {length} frames")
    stacked = np.concatenate(parts)
    return stacked[:, :observed], stacked[:, observed:]


def constant_velocity(observed: np.ndarray, predicted: int = PREDICTED) -> np.ndarray:
    """(W, predicted, 2) m: each walk continued by its last observed displacement per frame."""
    step = observed[:, -1] - observed[:, -2]
    return observed[:, -1:] + step[:, None] * np.arange(1, predicted + 1)[None, :, None]


def displacement_errors(prediction: np.ndarray, future: np.ndarray) -> tuple[float, float]:
    """(ADE, FDE) m of ``prediction`` against ``future``, both (W, H, 2), averaged over the windows."""
    distances = np.linalg.norm(prediction - future, axis=-1)
    return float(distances.mean()), float(distances[:, -1].mean())


def velocity_pairs(scenes: list[Scene]) -> tuple[np.ndarray, np.ndarray]:
    """The (v_t, v_t+1) pairs (N, 2) m/s of consecutive frames of every walk of ``scenes``: the
    constant-velocity guess and what the pedestrian did next, the data the motion GMM is fitted to."""
    nominal, executed = [], []
    for scene in scenes:
        for run in consecutive_runs(scene):
            velocities = np.diff(run, axis=0) / OBSERVATION_PERIOD
            nominal.append(velocities[:-1])
            executed.append(velocities[1:])
    return np.concatenate(nominal), np.concatenate(executed)


def leave_one_out(paper_gmm: tuple[tuple[float, ...], tuple[float, ...], float]) -> list[dict[str, Any]]:
    """Per test scene: constant velocity's ADE/FDE, the GMM fitted on the four other scenes and the
    mean log-likelihood of the test scene's velocity pairs under it and under ``paper_gmm``
    (weights, stds, lateral ratio)."""
    scenes = {name: load_scene(name) for name in SCENES}
    rows = []
    for test, scene in scenes.items():
        observed, future = windows(scene)
        ade, fde = displacement_errors(constant_velocity(observed), future)
        fit = fit_motion_gmm(*velocity_pairs([s for name, s in scenes.items() if name != test]))
        pairs = velocity_pairs([scene])
        rows.append(
            {
                "scene": test,
                "windows": len(observed),
                "cv_ade": ade,
                "cv_fde": fde,
                "gmm_weights": list(fit.weights),
                "gmm_stds": list(fit.stds),
                "gmm_lateral_ratio": fit.lateral_ratio,
                "test_log_likelihood_fitted": mean_log_likelihood(
                    pairs[0], pairs[1], fit.weights, fit.stds, fit.lateral_ratio
                ),
                "test_log_likelihood_paper": mean_log_likelihood(pairs[0], pairs[1], *paper_gmm),
            }
        )
    return rows


def _frame_grid(recording: Recording) -> tuple[np.ndarray, np.ndarray]:
    """(F, P, 2) m positions of the P pedestrians of ``recording`` at its F frames (NaN where one
    is not recorded) and (F, P, 2) m/s velocities: the displacement from the frame before over
    0.4 s, 0 where that frame is missing."""
    frames = [np.rint(t.times / OBSERVATION_PERIOD).astype(np.int64) for t in recording.trajectories]
    count = max(int(f.max()) for f in frames) + 1
    positions = np.full((count, len(frames), 2), np.nan)
    for p, (f, trajectory) in enumerate(zip(frames, recording.trajectories, strict=True)):
        positions[f, p] = trajectory.positions
    velocities = np.zeros_like(positions)
    velocities[1:] = (positions[1:] - positions[:-1]) / OBSERVATION_PERIOD
    return positions, np.nan_to_num(velocities, nan=0.0)


def scene_samples(
    scene: Scene, spec: PredictorSpec, radius: float, observed: int = OBSERVED, chunk: int = 2048
) -> PredictorSamples:
    """The learned predictor's samples of every :func:`windows` window of ``scene``: its inputs at
    the window's last observed frame (own ``[x, y, v_x, v_y, radius]``, the ``spec.num_neighbors``
    nearest other pedestrians recorded then within ``spec.sensing_radius``) and the ``spec.horizon``
    frames after as targets; ``turn`` the angle between the last observed and the last true
    displacement. Every pedestrian gets the same ``radius`` m (the files have none)."""
    if abs(spec.dt - OBSERVATION_PERIOD) > 1e-9:
        raise ValueError(f"spec.dt must be the data's frame period {OBSERVATION_PERIOD} s, got {spec.dt}")
    H = spec.horizon
    own, neighbours, targets, turn = [], [], [], []
    for recording in scene.recordings:
        positions, velocities = _frame_grid(recording)
        present = ~np.isnan(positions[..., 0])
        agents = np.concatenate([np.nan_to_num(positions), velocities, np.full(present.shape + (1,), radius)], -1)
        # (pedestrian, last observed frame) of every window: a run of consecutive frames long enough
        runs = np.lib.stride_tricks.sliding_window_view(present, observed + H, axis=0).all(-1)  # (F', P)
        frame, pedestrian = np.nonzero(runs)
        last = frame + observed - 1
        future = last[:, None] + np.arange(1, H + 1)[None, :]
        for part in range(0, len(last), chunk):
            k, p = last[part : part + chunk], pedestrian[part : part + chunk]
            mine = torch.from_numpy(agents[k, p])
            valid = torch.from_numpy(present[k] & (np.arange(present.shape[1])[None, :] != p[:, None]))
            slots = nearest_candidates(
                mine[:, :2], torch.from_numpy(agents[k]), valid, spec.num_neighbors, spec.sensing_radius
            )
            truth = torch.from_numpy(positions[future[part : part + chunk], p[:, None]])
            own.append(mine)
            neighbours.append(slots)
            targets.append(truth)
            turn.append(angle_between(mine[:, 2:4], truth[:, -1] - truth[:, -2]))
    as_float = lambda parts: torch.cat(parts).float()  # noqa: E731
    return PredictorSamples(as_float(own), as_float(neighbours), as_float(targets), as_float(turn))


def learned_leave_one_out(
    spec: PredictorSpec, radius: float, iterations: int, batch_size: int, lr: float, seed: int
) -> list[dict[str, Any]]:
    """Per test scene: the ADE/FDE (m) of the learned predictor fitted (:func:`fit_predictor`, the
    same ``seed`` for every fold) on the four other scenes' samples, and of constant velocity on the
    same samples (the check that they are :func:`windows`'s)."""
    samples = {name: scene_samples(load_scene(name), spec, radius) for name in SCENES}
    rows = []
    for test in SCENES:
        train = [s for name, s in samples.items() if name != test]
        joined = PredictorSamples(
            *(torch.cat([getattr(s, f) for s in train]) for f in ("own", "neighbours", "targets", "turn"))
        )
        torch.manual_seed(seed)
        net = PredictorNet(spec)
        mse = fit_predictor(net, joined, iterations, batch_size, lr, seed)
        held = samples[test]
        with torch.no_grad():
            learned = net.eval()(held.own, held.neighbours).double().numpy()
        straight = extrapolate(held.own[:, :2].double(), held.own[:, 2:4].double(), spec.horizon, spec.dt)
        truth = held.targets.double().numpy()
        rows.append(
            {
                "scene": test,
                "samples": len(held),
                "train_samples": len(joined),
                "train_mse": mse,
                "learned": displacement_errors(learned, truth),
                "constant_velocity": displacement_errors(straight.numpy(), truth),
            }
        )
    return rows
