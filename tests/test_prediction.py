"""Trajectory predictors: constant velocity by hand, the learned one against held-out turning
pedestrians, one input builder for the world and the observation, checkpoints and their errors."""

import math

import pytest
import torch

import marl_crowd
from marl_crowd.policies.files import UnreadableFileError
from marl_crowd.policies.observation import split_observation
from marl_crowd.policies.prediction import (
    ConstantVelocityPredictor,
    LearnedPredictor,
    PredictorNet,
    PredictorSpec,
    build_predictor,
    constant_velocity,
    displacement_error,
    read_predictor_file,
)
from marl_crowd.policies.prediction.fit import fit_predictor
from marl_crowd.policies.prediction.inputs import inputs_from_observation, inputs_from_state
from marl_crowd.policies.prediction.learned import checkpoint, net_from_checkpoint

TRAIN = ["--num-worlds", "24", "--steps", "120", "--iterations", "500", "--batch-size", "512"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A predictor trained by marl-crowd train_predictor on the paper world (small data set)."""
    from marl_crowd.commands import train_predictor as script

    path = str(tmp_path_factory.mktemp("predictor") / "predictor.pt")
    script.main(["--out", path, *TRAIN])
    return script, path


def test_constant_velocity_by_hand():
    positions, velocities = torch.tensor([[1.0, 2.0]]), torch.tensor([[0.5, -1.0]])
    expected = torch.tensor([[[1.05, 1.9], [1.1, 1.8], [1.15, 1.7]]])
    torch.testing.assert_close(constant_velocity(positions, velocities, 3, 0.1), expected)
    with pytest.raises(ValueError, match="horizon must be an integer >= 1"):
        ConstantVelocityPredictor(horizon=0)
    with pytest.raises(ValueError, match="dt must be > 0"):
        ConstantVelocityPredictor(dt=0.0)


def test_an_untrained_learned_predictor_is_constant_velocity():
    spec = PredictorSpec(horizon=4)
    own, neighbours = torch.randn(7, 5), torch.randn(7, spec.num_neighbors, 6)
    torch.testing.assert_close(PredictorNet(spec)(own, neighbours), constant_velocity(own[:, :2], own[:, 2:4], 4, 0.1))


def test_learned_predictor_beats_constant_velocity_on_held_out_turning_pedestrians(trained):
    script, path = trained
    net = net_from_checkpoint(read_predictor_file(path))
    spec = net.spec
    # held out: other worlds (seed 7, not the script's 0 and 1), with more pedestrians than in training
    samples = script.collect(16, 80, seed=7, num_pedestrians=24).samples(spec)
    turning = samples.turn > math.radians(30)
    assert turning.sum() > 500  # enough turning pedestrians (SFM avoidance, new goals on arrival)
    with torch.no_grad():
        learned = displacement_error(net(samples.own, samples.neighbours), samples.targets)
    straight = displacement_error(
        constant_velocity(samples.own[:, :2], samples.own[:, 2:4], spec.horizon, spec.dt), samples.targets
    )
    assert learned[turning].mean() < 0.95 * straight[turning].mean()
    assert learned.mean() < straight.mean()
    held_out = read_predictor_file(path)["metadata"]["held_out"]  # what the script measured and saved
    assert held_out["ade_learned_turning"] < held_out["ade_constant_velocity_turning"]


def test_checkpoint_round_trip_and_bad_files(trained, tmp_path):
    _, path = trained
    data = read_predictor_file(path)
    assert data["spec"]["horizon"] == 5 and data["spec"]["dt"] == 0.1
    net = net_from_checkpoint(data)
    copy = tmp_path / "copy.pt"
    net.save(copy, metadata=data["metadata"])
    with pytest.raises(FileExistsError):
        net.save(copy)
    own, neighbours = torch.randn(9, 5), torch.randn(9, 4, 6)
    with torch.no_grad():
        reloaded = net_from_checkpoint(read_predictor_file(copy))
        torch.testing.assert_close(reloaded(own, neighbours), net(own, neighbours))

    with pytest.raises(FileNotFoundError, match="no trajectory-predictor checkpoint"):
        read_predictor_file(tmp_path / "missing.pt")
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    with pytest.raises(UnreadableFileError, match="the file is empty.*train_predictor.py"):
        read_predictor_file(empty)
    other = tmp_path / "other.pt"
    torch.save({"format": "marl_crowd.learned_pedestrian", "version": 1}, other)
    with pytest.raises(UnreadableFileError, match="its format is 'marl_crowd.learned_pedestrian'"):
        read_predictor_file(other)
    torch.save({**checkpoint(net), "version": 99}, other)
    with pytest.raises(UnreadableFileError, match="format version 99"):
        read_predictor_file(other)
    bad_spec = {**checkpoint(net), "spec": {**data["spec"], "horizon": 0}}
    with pytest.raises(ValueError, match="PredictorSpec.horizon must be an integer >= 1"):
        net_from_checkpoint(bad_spec)
    with pytest.raises(UnreadableFileError, match="weights do not fit"):  # weights of another shape
        net_from_checkpoint({**checkpoint(net), "spec": {**data["spec"], "hidden_sizes": [8]}})


def test_bad_specs_and_configs_name_the_field():
    with pytest.raises(ValueError, match="PredictorSpec.num_neighbors must be an integer >= 1"):
        PredictorSpec(num_neighbors=0)
    with pytest.raises(ValueError, match="PredictorSpec.activation must be one of"):
        PredictorSpec(activation="sigmoid")
    with pytest.raises(ValueError, match="predictor kind must be one of"):
        build_predictor({"kind": "oracle"})
    with pytest.raises(ValueError, match="exactly 'checkpoint'"):
        build_predictor({"kind": "learned", "path": "predictor.pt"})


def test_observation_inputs_are_the_state_inputs_when_every_pedestrian_is_observed():
    # one robot that sees all 6 pedestrians: slot j's neighbours among the other slots are the
    # pedestrian's neighbours in the world, so the two input builders must agree
    world = marl_crowd.make_world(3, seed=2, num_pedestrians=6, num_obstacles=6, sensing_radius=30.0)
    for _ in range(15):
        world.step(torch.zeros(3, 1, 2))
    spec = PredictorSpec(num_neighbors=3, sensing_radius=30.0)
    own, neighbours = inputs_from_state(
        world.positions, world.velocities, world.radii, world.present, 1, 3, 30.0, see_robots=False
    )
    parts = split_observation(world.observations()[:, 0], world.layout.to_dict())
    observed_own, observed_neighbours = inputs_from_observation(
        parts, spec.num_neighbors, spec.sensing_radius, see_robots=False
    )
    order = torch.cdist(parts.obstacle_pos, world.positions[:, 1:]).argmin(-1)  # slot -> pedestrian
    index = order.unsqueeze(-1)
    torch.testing.assert_close(observed_own, torch.gather(own, 1, index.expand(-1, -1, 5)))
    torch.testing.assert_close(observed_neighbours, torch.gather(neighbours, 1, index[..., None].expand(-1, -1, 3, 6)))
    # see_robots adds the observing robot: its offset is the robot's position minus the pedestrian's
    _, with_robot = inputs_from_observation(parts, 6, 30.0, see_robots=True)
    robot_offset = parts.position[:, None] - parts.obstacle_pos
    assert torch.isclose(with_robot[..., :2], robot_offset[:, :, None]).all(-1).any(-1).all()


def test_masked_slots_do_not_change_the_learned_predictions_of_the_others():
    net = PredictorNet(PredictorSpec(num_neighbors=3))
    torch.nn.init.normal_(net.mlp[-1].weight, std=0.3)  # a predictor that uses its neighbour inputs
    predictor = LearnedPredictor(net)
    world = marl_crowd.make_world(4, seed=1, num_pedestrians=8, num_obstacles=5)
    obs = world.observations()[:, 0]
    obs[:, 8 + 6 * 3 + 5] = 0.0  # slots 3 and 4 empty
    obs[:, 8 + 6 * 4 + 5] = 0.0
    layout = world.layout.to_dict()
    before = predictor(split_observation(obs, layout))
    changed = obs.clone()
    changed[:, 8 + 18 : 8 + 18 + 5] = torch.randn(4, 5) * 3  # values of a masked slot
    changed[:, 8 + 24 : 8 + 24 + 5] = torch.randn(4, 5) * 3
    after = predictor(split_observation(changed, layout))
    assert torch.equal(before[:, :3], after[:, :3])
    changed[:, 8 : 8 + 2] += 0.5  # an observed neighbour moves: the others' predictions change
    assert not torch.equal(predictor(split_observation(changed, layout))[:, 1:3], before[:, 1:3])


def test_same_seed_same_data_and_fit(trained):
    script, _ = trained
    first, second = script.collect(4, 20, seed=3), script.collect(4, 20, seed=3)
    assert torch.equal(first.positions, second.positions) and torch.equal(first.nominal, second.nominal)
    samples = first.samples(PredictorSpec())
    nets = []
    for _ in range(2):
        torch.manual_seed(0)  # the same initial weights
        nets.append(PredictorNet(PredictorSpec()))
        fit_predictor(nets[-1], samples, iterations=20, batch_size=64, lr=1e-2, seed=5)
    for a, b in zip(nets[0].state_dict().values(), nets[1].state_dict().values(), strict=True):
        assert torch.equal(a, b)
