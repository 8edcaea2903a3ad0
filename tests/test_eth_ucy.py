"""The ETH/UCY loader against hand-read lines of the files, and recorded pedestrians replayed in a world:
positions as the data's at every step (entries and exits included), the replace protocol, seeds, errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import marl_crowd
from marl_crowd.real_crowds.eth_ucy import SCENES, load_file, load_scene, parse
from marl_crowd.real_crowds.replay import ReplayTable

# crowds_zara01.txt, read with `sed -n 1,3p` and `awk -F'\t' '$2==5.0'` (pedestrian 5: 25 rows, frames 0..240):
#   0.0  1.0  13.4487205051  3.93788669527
#   0.0  2.0  13.3434879503  4.43907227467
#   0.0  5.0  8.7132555385   4.4152062947
#   10.0 5.0  8.36051601476  4.36365577796
#   240.0 5.0 0.0580883702566 3.17417533619
ZARA1_5 = [(0.0, 8.7132555385, 4.4152062947), (0.4, 8.36051601476, 4.36365577796)]


def trajectory(recording, pedestrian):
    (found,) = [t for t in recording.trajectories if t.id == pedestrian]
    return found


def test_the_loader_reads_the_hand_read_lines():
    zara1 = load_file("crowds_zara01")
    assert zara1.first_frame == 0
    first = trajectory(zara1, 1)
    assert first.start == 0.0 and tuple(first.positions[0]) == (13.4487205051, 3.93788669527)
    assert tuple(trajectory(zara1, 2).positions[0]) == (13.3434879503, 4.43907227467)
    five = trajectory(zara1, 5)
    assert len(five.times) == 25 and five.start == 0.0 and five.end == pytest.approx(240 * 0.04)
    for (t, x, y), time, position in zip(ZARA1_5, five.times, five.positions, strict=False):
        assert time == pytest.approx(t) and tuple(position) == (x, y)
    assert tuple(five.positions[-1]) == (0.0580883702566, 3.17417533619)


def test_interpolation_at_a_hand_computed_mid_point():
    five = trajectory(load_file("crowds_zara01"), 5)
    (_, x0, y0), (_, x1, y1) = ZARA1_5
    # halfway between frames 0 and 10 (0.2 s), and a quarter of the way (0.1 s, one world step)
    np.testing.assert_allclose(five.positions_at([0.2]), [[(x0 + x1) / 2, (y0 + y1) / 2]], rtol=0, atol=1e-12)
    np.testing.assert_allclose(five.positions_at([0.1]), [[0.75 * x0 + 0.25 * x1, 0.75 * y0 + 0.25 * y1]], atol=1e-12)
    np.testing.assert_allclose(five.velocities_at([0.1]), [[(x1 - x0) / 0.4, (y1 - y0) / 0.4]], atol=1e-12)
    with pytest.raises(ValueError, match="no extrapolation"):
        five.positions_at([9.7])


def test_the_scenes_hold_their_files_and_their_figures():
    assert set(SCENES) == {"eth", "hotel", "univ", "zara1", "zara2"}
    univ = load_scene("univ")
    assert [r.name for r in univ.recordings] == ["students001.txt", "students003.txt"]
    zara1 = load_scene("zara1")
    assert zara1.span == pytest.approx(9010 * 0.04)  # frames 0..9010
    extent = zara1.extent
    points = zara1.recordings[0].points
    assert extent[0, 0] == points[:, 0].min() and extent[1, 1] == points[:, 1].max()
    # the most present at once, counted independently: at each frame, who is between first and last frame
    recording = zara1.recordings[0]
    times = np.unique(np.concatenate([t.times for t in recording.trajectories]))
    most = max(sum(t.start - 1e-9 <= f <= t.end + 1e-9 for t in recording.trajectories) for f in times)
    assert zara1.max_present == most == 20


def test_bad_input_is_refused_by_name():
    with pytest.raises(ValueError, match=r"unknown ETH/UCY scene 'zara3'; the scenes: \['eth', 'hotel'"):
        load_scene("zara3")
    with pytest.raises(ValueError, match=r"bad\.txt, line 2: expected 'frame id x y'"):
        parse("0\t1\t1.0\t2.0\n10\t1\t1.5\n", "bad.txt")
    with pytest.raises(ValueError, match=r"bad\.txt, line 3: expected .*not an integer"):
        parse("0\t1\t1.0\t2.0\n\n10.5\t1\t1.5\t2.0\n", "bad.txt")
    with pytest.raises(ValueError, match=r"bad\.txt, line 2: .*not finite"):
        parse("0\t1\t1.0\t2.0\n10\t1\tnan\t2.0\n", "bad.txt")
    with pytest.raises(ValueError, match=r"bad\.txt, line 3: pedestrian 1 is already observed in frame 0"):
        parse("0\t1\t1.0\t2.0\n10\t1\t1.0\t2.0\n0\t1\t1.0\t2.0\n", "bad.txt")
    with pytest.raises(ValueError, match="no observation"):
        parse("\n", "empty.txt")


def replay_world(num_worlds=4, seed=0, **options):
    options = {"scenario": "eth_ucy[scene=zara1]", "pedestrian_policy": "replay", "num_pedestrians": 20} | options
    return marl_crowd.make_world(num_worlds, seed=seed, **options)


def reference(world, b):
    """{id: position (2,)} of the pedestrians the recording has at world b's replay time, from the loader."""
    recording = world.replay.scene.recordings[int(world.replay_recording[b])]
    t = float(world.replay_time[b])
    removed = int(world.replay_removed[b])
    return {
        tr.id: tr.positions_at([t])[0]
        for tr in recording.trajectories
        if tr.start - 1e-9 <= t <= tr.end + 1e-9 and tr.id != removed
    }


def check_against_the_data(world):
    R = world.num_robots
    ids = world.replay_ids
    assert torch.equal(world.present[:, R:], ids >= 0)
    for b in range(world.num_worlds):
        expected = reference(world, b)
        shown = {int(i): world.positions[b, R + p].double().numpy() for p, i in enumerate(ids[b].tolist()) if i >= 0}
        assert set(shown) == set(expected), (b, float(world.replay_time[b]))
        for pedestrian, position in expected.items():
            np.testing.assert_allclose(shown[pedestrian], position, rtol=0, atol=2e-6)


def test_replayed_pedestrians_are_where_the_data_has_them_at_every_step():
    world = replay_world(num_worlds=3, seed=1, max_steps=1000)
    R, entries, exits = world.num_robots, 0, 0
    check_against_the_data(world)
    previous = world.replay_ids.clone()
    for _ in range(300):
        world.step(torch.zeros(3, 1, 2))
        world.present[:, :R] = True  # keep the robot in, whatever it hits: the crowd is what is checked
        ids = world.replay_ids
        check_against_the_data(world)
        kept = (previous >= 0) & (ids >= 0)
        assert torch.equal(previous[kept], ids[kept])  # a pedestrian keeps its slot, or it is a new one
        entries += int(((ids >= 0) & ~torch.isin(ids, previous[previous >= 0])).sum())
        exits += int(((previous >= 0) & (ids != previous)).sum())
        previous = ids.clone()
    assert entries > 5 and exits > 5  # the windows hold entries and exits, checked above step by step
    assert world._fused is None  # replaying worlds step batched


def test_replayed_velocities_and_time():
    world = replay_world(num_worlds=2, seed=3)
    t0 = world.replay_time.clone()
    world.step(torch.zeros(2, 1, 2))
    torch.testing.assert_close(world.replay_time, t0 + 0.1, rtol=0, atol=1e-12)
    R = world.num_robots
    for b in range(2):
        recording = world.replay.scene.recordings[0]
        for p, pedestrian in enumerate(world.replay_ids[b].tolist()):
            if pedestrian >= 0:
                v = trajectory(recording, pedestrian).velocities_at([float(world.replay_time[b])])[0]
                np.testing.assert_allclose(world.velocities[b, R + p].double().numpy(), v, atol=1e-5)


def test_the_worlds_of_a_batch_replay_different_windows_and_a_seed_fixes_them():
    a, b = replay_world(num_worlds=8, seed=5), replay_world(num_worlds=8, seed=5)
    assert torch.equal(a.replay_start, b.replay_start) and len(set(a.replay_start.tolist())) == 8
    for _ in range(20):
        a.step(torch.full((8, 1, 2), 0.5))
        b.step(torch.full((8, 1, 2), 0.5))
    assert torch.equal(a.positions, b.positions) and torch.equal(a.replay_ids, b.replay_ids)
    assert not torch.equal(replay_world(num_worlds=8, seed=6).replay_start, a.replay_start)


def test_sampled_robots_start_on_recorded_positions_clear_of_the_crowd():
    world = replay_world(num_worlds=16, seed=2)
    points = torch.from_numpy(world.replay.scene.recordings[0].points).float()
    for where in (world.positions[:, 0], world.goals[:, 0]):
        assert (torch.cdist(where, points, compute_mode="donot_use_mm_for_euclid_dist").amin(dim=1) == 0).all()
    assert ((world.positions[:, 0] - world.goals[:, 0]).norm(dim=-1) >= 8.0).all()  # the robot's start-goal distance
    assert (world.robot_clearance() > 0).all()
    assert world.step_budget is None and (world.replay_removed == -1).all()


def test_the_replace_protocol_removes_the_pedestrian_the_robot_replaces():
    world = replay_world(num_worlds=6, seed=4, scenario="eth_ucy[scene=zara1,robot=replace]")
    recording = world.replay.scene.recordings[0]
    for b in range(6):
        walk = trajectory(recording, int(world.replay_removed[b]))
        t = float(world.replay_time[b])
        assert walk.start <= t < walk.start + 0.1  # the window starts at the walk's first grid time
        np.testing.assert_allclose(world.positions[b, 0].double().numpy(), walk.positions_at([t])[0], atol=2e-6)
        np.testing.assert_allclose(world.goals[b, 0].double().numpy(), walk.positions[-1], atol=2e-6)
        assert int(world.step_budget[b]) == math.ceil(2.0 * (walk.end - t) / 0.1 - 1e-9)
        assert np.hypot(*(walk.positions[-1] - walk.positions_at([t])[0])) >= 2.0
    removed = world.replay_removed[:, None]
    for _ in range(50):
        world.step(torch.zeros(6, 1, 2))
        assert not (world.replay_ids == removed).any()
        check_against_the_data(world)  # the reference leaves the removed pedestrian out too


def test_a_centred_scene_is_the_same_replay_shifted_to_the_origin():
    offset = -load_scene("zara1").extent.mean(axis=0)
    centred = load_scene("zara1", centre=True)
    np.testing.assert_allclose(centred.extent.mean(axis=0), [0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(centred.extent, load_scene("zara1").extent + offset)
    spec = "eth_ucy[scene=zara1,robot=replace{}]"
    plain, moved = (replay_world(num_worlds=3, seed=4, scenario=spec.format(extra)) for extra in ("", ",centre=True"))
    shift = torch.tensor(offset, dtype=torch.float32)
    for _ in range(30):
        for world in (plain, moved):
            world.step(world.goals[:, :1] - world.positions[:, :1])  # robots head for their goals
        assert torch.equal(plain.replay_ids, moved.replay_ids) and torch.equal(plain.present, moved.present)
        torch.testing.assert_close(
            moved.positions[plain.present], (plain.positions + shift)[plain.present], atol=2e-4, rtol=0
        )
    check_against_the_data(moved)
    with pytest.raises(ValueError, match="option centre must be True or False"):
        replay_world(num_worlds=1, seed=0, scenario="eth_ucy[scene=zara1,centre=1]")


def test_the_replace_budget_ends_the_episode():
    # small agents, so that most robots standing still are not walked into and time out at their own budget
    world = replay_world(
        num_worlds=6,
        seed=7,
        scenario="eth_ucy[scene=zara1,robot=replace,time_factor=1.0]",
        robot_radius=0.1,
        pedestrian_radius=0.1,
    )
    budget = world.step_budget.clone()
    assert len(set(budget.tolist())) > 1  # each world its own
    timeouts = 0
    for k in range(1, int(budget.max()) + 1):
        running = world.present[:, 0].clone()
        assert not (running & (budget < k)).any()  # no episode outlives its budget
        result = world.step(torch.zeros(6, 1, 2))
        assert torch.equal(result.truncated[:, 0], running & ~result.terminated[:, 0] & (budget == k))
        timeouts += int(result.truncated.sum())
    assert timeouts >= 3


def test_the_replay_and_its_scenario_go_together():
    with pytest.raises(ValueError, match="pedestrian_policy 'replay' moves recorded pedestrians: scenario must"):
        marl_crowd.make_world(1, pedestrian_policy="replay")
    with pytest.raises(ValueError, match="replays a recording: pedestrian_policy must be 'replay'"):
        marl_crowd.make_world(1, scenario="eth_ucy[scene=eth]", pedestrian_policy="sfm", num_pedestrians=27)
    with pytest.raises(ValueError, match="num_pedestrians must be >= 27, the most pedestrians present at once"):
        marl_crowd.make_world(1, scenario="eth_ucy[scene=eth]", pedestrian_policy="replay", num_pedestrians=20)
    with pytest.raises(ValueError, match=r"option scene must be one of \['eth', 'hotel', 'univ', 'zara1', 'zara2'\]"):
        replay_world(scenario="eth_ucy[scene=zara3]")
    with pytest.raises(ValueError, match=r"option robot must be one of \['sample', 'replace'\]"):
        replay_world(scenario="eth_ucy[robot=teleport]")
    with pytest.raises(ValueError, match="option time_factor must be a finite number >= 1"):
        replay_world(scenario="eth_ucy[robot=replace,time_factor=0.5]")
    with pytest.raises(ValueError, match="pedestrians_react_to_robots must be False"):
        replay_world(pedestrians_react_to_robots=True)
    with pytest.raises(ValueError, match="eth_ucy cannot be mixed with other scenarios"):
        replay_world(scenario="eth_ucy,paper")
    with pytest.raises(ValueError, match="num_robots=1"):
        replay_world(scenario="eth_ucy[robot=replace]", num_robots=2)
    with pytest.raises(ValueError, match="recorded pedestrians .* step on the batched path"):
        replay_world(step_path="fused").step(torch.zeros(4, 1, 2))
    with pytest.raises(ValueError, match="this world replays no recording"):
        _ = marl_crowd.make_world(1).replay_ids


def test_every_scene_replays():
    for scene, slots in {"eth": 27, "hotel": 18, "univ": 75, "zara1": 20, "zara2": 20}.items():
        assert load_scene(scene).max_present == slots
        # the slots are the fewest that hold the scene: at its busiest 0.4 s grid time, all are taken
        table = ReplayTable(load_scene(scene), 0.4, torch.device("cpu"))
        assert table.ids.shape[1] == slots and int((table.ids >= 0).sum(dim=1).max()) == slots
    world = replay_world(num_worlds=4, scenario="eth_ucy[scene=univ]", num_pedestrians=80)
    assert world.replay_ids.shape == (4, 80) and (world.replay_ids[:, 75:] == -1).all()
    world.step(torch.zeros(4, 1, 2))
    check_against_the_data(world)


def test_the_placement_extent_holds_every_start_goal_and_recorded_position():
    world = replay_world(num_worlds=32, seed=8)
    extent = world.scenario.placement_extent
    reach = max(float(world.positions.abs().max()), float(world.goals.abs().max()))
    assert reach <= extent and extent == float(np.abs(load_scene("zara1").extent).max())
    replay_world(wall_half_extent=extent)
    with pytest.raises(ValueError, match=rf"wall_half_extent must be >= {extent:.3f} m"):
        replay_world(wall_half_extent=1.0)


def test_a_scripted_state_keeps_the_recorded_presence():
    world = replay_world(num_worlds=2, seed=9)
    for _ in range(5):
        world.step(torch.zeros(2, 1, 2))
    world.set_state(goals=world.goals.clone())
    assert int(world.steps.max()) == 0
    assert torch.equal(world.present[:, 1:], world.replay_ids >= 0)
