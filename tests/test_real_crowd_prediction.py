"""The prediction benchmark on ETH/UCY (marl_crowd.real_crowds.prediction): windows, constant
velocity and displacement errors by hand, gaps, and the leave-one-out table's shape."""

from __future__ import annotations

import numpy as np
import pytest

from marl_crowd.real_crowds import prediction
from marl_crowd.real_crowds.eth_ucy import Recording, Scene, Trajectory, load_scene


def scene_of(*walks: tuple[np.ndarray, np.ndarray]) -> Scene:
    trajectories = tuple(Trajectory(i, times, positions) for i, (times, positions) in enumerate(walks))
    return Scene("test", (Recording("test", 0, trajectories),))


def straight(frames: int, start: float = 0.0, speed: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    times = start + 0.4 * np.arange(frames)
    return times, np.stack([speed * times, np.zeros(frames)], axis=1)


def test_windows_of_consecutive_frames_and_a_gap_splits_a_walk():
    observed, future = prediction.windows(scene_of(straight(25)))
    assert observed.shape == (6, 8, 2) and future.shape == (6, 12, 2)  # 25 - 20 + 1
    np.testing.assert_allclose(future[0, 0], [0.4 * 8, 0.0])
    times, positions = straight(40)
    cut = np.r_[0:22, 24:40]  # frames 22 and 23 missing: runs of 22 and 16 frames
    observed, _ = prediction.windows(scene_of((times[cut], positions[cut])))
    assert len(observed) == 3  # 22 - 20 + 1, and none from the 16-frame run
    with pytest.raises(ValueError, match="no walk of 20 frames"):
        prediction.windows(scene_of(straight(19)))


def test_constant_velocity_is_exact_on_a_straight_walk_and_errors_by_hand():
    observed, future = prediction.windows(scene_of(straight(20, speed=1.3)))
    assert prediction.displacement_errors(prediction.constant_velocity(observed), future) == pytest.approx((0, 0))
    # a walk that stops dead after its 8 observed frames: CV overshoots by 0.4 m per frame and speed
    times, positions = straight(20)
    positions[8:] = positions[7]
    observed, future = prediction.windows(scene_of((times, positions)))
    ade, fde = prediction.displacement_errors(prediction.constant_velocity(observed), future)
    assert ade == pytest.approx(0.4 * np.arange(1, 13).mean()) and fde == pytest.approx(0.4 * 12)


def test_velocity_pairs_are_consecutive_frame_velocities():
    times, positions = straight(5, speed=1.0)
    positions[:, 1] = [0.0, 0.0, 0.4, 0.8, 0.8]
    nominal, executed = prediction.velocity_pairs([scene_of((times, positions))])
    np.testing.assert_allclose(nominal, [[1.0, 0.0], [1.0, 1.0], [1.0, 1.0]])
    np.testing.assert_allclose(executed, [[1.0, 1.0], [1.0, 1.0], [1.0, 0.0]])


def test_real_scenes_give_windows_and_published_rows_cover_every_scene():
    observed, future = prediction.windows(load_scene("zara1"))
    assert len(observed) > 1000 and np.isfinite(future).all()
    for figures in prediction.PUBLISHED.values():
        assert set(figures) == {"eth", "hotel", "univ", "zara1", "zara2"}


# -- the learned predictor's samples -----------------------------------------------------------


def test_learned_samples_by_hand_inputs_neighbours_and_targets():
    from marl_crowd.policies.prediction.learned import PredictorSpec

    spec = PredictorSpec(horizon=12, dt=0.4, num_neighbors=2, sensing_radius=3.0)
    walker = straight(20, speed=1.0)  # one window: frames 0..19, last observed frame 7 (t = 2.8 s)
    beside = (walker[0][5:10], walker[1][5:10] + [0.0, 1.0])  # 1 m to its left at frames 5..9
    far = (walker[0], walker[1] + [0.0, 5.0])  # always recorded, 5 m away: out of sensing range
    samples = prediction.scene_samples(scene_of(walker, beside, far), spec, radius=0.3)
    assert len(samples) == 2  # the walker's window and the far one's (the neighbour is too short)
    first = 0 if samples.own[0, 1] == 0 else 1
    own, slots = samples.own[first].double(), samples.neighbours[first].double()
    np.testing.assert_allclose(own.numpy(), [2.8, 0.0, 1.0, 0.0, 0.3], atol=1e-6)
    # the neighbour at frame 7, relative, with its velocity and radius, then an empty slot
    np.testing.assert_allclose(slots.numpy(), [[0.0, 1.0, 1.0, 0.0, 0.3, 1.0], [0.0] * 6], atol=1e-6)
    np.testing.assert_allclose(samples.targets[first, :, 0].double().numpy(), 0.4 * np.arange(8, 20), atol=1e-5)
    assert float(samples.turn[first]) == pytest.approx(0.0)
    with pytest.raises(ValueError, match="frame period 0.4 s"):
        prediction.scene_samples(scene_of(walker), PredictorSpec(horizon=12, dt=0.1), radius=0.3)


def test_learned_samples_of_a_real_scene_are_its_windows():
    from marl_crowd.policies.prediction.learned import PredictorSpec

    scene = load_scene("zara1")
    samples = prediction.scene_samples(scene, PredictorSpec(horizon=12, dt=0.4), radius=0.4)
    observed, future = prediction.windows(scene)
    assert len(samples) == len(observed)
    # constant velocity from the samples' last position and velocity is the windows' constant velocity
    steps = 0.4 * np.arange(1, 13)[None, :, None]
    from_samples = samples.own[:, None, :2].double().numpy() + samples.own[:, None, 2:4].double().numpy() * steps
    errors = prediction.displacement_errors(from_samples, samples.targets.double().numpy())
    assert errors == pytest.approx(
        prediction.displacement_errors(prediction.constant_velocity(observed), future), abs=1e-5
    )
    assert float(samples.neighbours[..., 5].sum(-1).mean()) > 1.0  # zara1's people walk in groups
