"""The torch ORCA (any device, no host synchronisation) against the numba kernel, step for step.

Both compute in float32 in RVO2's order of operations, so on every scene here they agree to the last
bit; the tests allow ATOL (1e-6 m/s, m) so that a platform that rounds differently still passes.
Whole runs integrate each backend's own velocities, so any difference would compound.
"""

import pytest
import torch
from test_orca import SCENES, circle_scene, random_crowd, run_scene

import marl_crowd
from marl_crowd.config import PedestrianConfig, WorldConfig
from marl_crowd.policies.pedestrians import ORCA, CrowdState, ORCAConfig, SocialForceConfig
from marl_crowd.policies.pedestrians import _orca_torch as orca_torch
from marl_crowd.policies.pedestrians.backends import use_torch

ATOL = 1e-6
needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


def with_backend(config: ORCAConfig | None, backend: str) -> ORCAConfig:
    return ORCAConfig(**{**vars(config or ORCAConfig()), "backend": backend})


@pytest.fixture
def lp3_problems(monkeypatch):
    """Counts the linear programs that needed LP3 (LP2 failed before its last line) in the torch ORCA."""
    counted = []
    solve = orca_torch._lp3

    def counting(dx, dy, px, py, count, begin, *args):
        counted.append(int((begin < count).sum()))
        return solve(dx, dy, px, py, count, begin, *args)

    monkeypatch.setattr(orca_torch, "_lp3", counting)
    return counted


@pytest.mark.parametrize("scene", SCENES.values(), ids=SCENES.keys())
def test_one_step_matches_the_kernel_on_random_crowds(scene, lp3_problems):
    scene = dict(scene)
    react, config = scene.pop("react", False), scene.pop("config", None)
    state = random_crowd(1, **scene)
    numba = ORCA(with_backend(config, "numba"), react)(state)
    torch.testing.assert_close(ORCA(with_backend(config, "torch"), react)(state), numba, atol=ATOL, rtol=0)
    assert sum(lp3_problems) > 0, "the scene exercises LP3"


def test_circle_runs_like_the_kernel(lp3_problems):
    # each backend integrates its own velocities through a jammed circle
    scene = circle_scene(2, 12)
    numba, numba_arrivals, _, _ = run_scene(ORCA(ORCAConfig(backend="numba")), scene, 150)
    ours, arrivals, gap, _ = run_scene(ORCA(ORCAConfig(backend="torch")), scene, 150)
    torch.testing.assert_close(ours, numba, atol=ATOL, rtol=0)
    assert torch.equal(arrivals, numba_arrivals) and gap > 0
    assert sum(lp3_problems) > 0


def backend_config(backend: str) -> WorldConfig:
    """The default world with both scripted pedestrian models on ``backend``."""
    return WorldConfig(
        pedestrians=PedestrianConfig(sfm=SocialForceConfig(backend=backend), orca=ORCAConfig(backend=backend))
    )


def world_run(backend: str, steps: int, num_worlds: int = 4, **kwargs) -> torch.Tensor:
    """Positions and velocities (T, B, N, 4) of a world (motion noise on) whose robots drive at their goals."""
    world = marl_crowd.make_world(num_worlds, seed=3, config=backend_config(backend), max_steps=100_000, **kwargs)
    R, history = world.num_robots, []
    for _ in range(steps):
        heading = world.goals[:, :R] - world.positions[:, :R]
        world.step(heading / heading.norm(dim=-1, keepdim=True).clamp_min(1e-6))
        history.append(torch.cat([world.positions, world.velocities], dim=-1))
    return torch.stack(history)


WORLDS = {
    "default": {},
    "dense": {"arena_size": 7.0},  # 20 pedestrians in 7 m x 7 m
    "react_to_robots": {"pedestrians_react_to_robots": True, "num_pedestrians": 12},
}


@pytest.mark.parametrize("kwargs", WORLDS.values(), ids=WORLDS.keys())
def test_world_runs_like_the_kernel(kwargs, lp3_problems):
    kwargs = dict(pedestrian_policy="orca", **kwargs)
    ours = world_run("torch", 60, **kwargs)
    torch.testing.assert_close(ours, world_run("numba", 60, **kwargs), atol=ATOL, rtol=0)
    assert sum(lp3_problems) > 0, "the crowd is dense enough for LP2 to fail"


@pytest.mark.slow
def test_long_dense_world_runs_like_the_kernel(lp3_problems):
    ours = world_run("torch", 400, pedestrian_policy="orca", arena_size=7.0)
    torch.testing.assert_close(
        ours, world_run("numba", 400, pedestrian_policy="orca", arena_size=7.0), atol=ATOL, rtol=0
    )
    assert sum(lp3_problems) > 1000


def moved(state: CrowdState, convert) -> CrowdState:
    """``state`` with ``convert`` applied to each of its tensors."""
    return CrowdState(*(convert(v) if isinstance(v, torch.Tensor) else v for v in vars(state).values()))


def test_edge_cases_match_the_kernel():
    # one pedestrian alone (no lines), robots absent, max_neighbors 1, a float64 state
    alone = random_crowd(4, num_worlds=3, num_pedestrians=1, present_robots=False)
    crowd = random_crowd(5, num_worlds=3, spread=2.0, present_robots=False)
    double = moved(crowd, lambda t: t.double() if t.is_floating_point() else t)
    for state, config, react in [
        (alone, ORCAConfig(), True),
        (alone, ORCAConfig(), False),
        (crowd, ORCAConfig(), True),
        (crowd, ORCAConfig(max_neighbors=1), True),
        (double, ORCAConfig(), False),
    ]:
        ours = ORCA(with_backend(config, "torch"), react)(state)
        numba = ORCA(with_backend(config, "numba"), react)(state)
        assert ours.dtype == numba.dtype == state.positions.dtype
        torch.testing.assert_close(ours, numba, atol=ATOL, rtol=0)


def test_chunks_of_worlds_give_the_same_result(monkeypatch):
    state = random_crowd(6, num_worlds=7, spread=3.0)
    whole = ORCA(ORCAConfig(backend="torch"))(state)
    monkeypatch.setattr(orca_torch, "PROBLEMS_PER_CHUNK", 40)  # two worlds of 20 pedestrians per chunk
    assert torch.equal(ORCA(ORCAConfig(backend="torch"))(state), whole)


def test_auto_backend_follows_the_device():
    assert not use_torch("auto", torch.device("cpu")) and use_torch("auto", torch.device("cuda"))
    assert use_torch("torch", torch.device("cpu")) and not use_torch("numba", torch.device("cuda"))


@pytest.mark.parametrize("config", [ORCAConfig, SocialForceConfig])
def test_bad_backend_names_the_field(config):
    with pytest.raises(ValueError, match=rf"{config.__name__}.backend must be one of \('auto', 'numba', 'torch'\)"):
        config(backend="gpu")


@needs_cuda
def test_cuda_tensors_run_the_torch_path_and_match_the_kernel(monkeypatch):
    state = random_crowd(7, spread=2.0)
    on_gpu = moved(state, lambda t: t.cuda())
    monkeypatch.setattr(ORCA, "_numba", lambda self, s: pytest.fail("the numba kernel ran on CUDA tensors"))
    ours = ORCA()(on_gpu)
    assert ours.device.type == "cuda"
    monkeypatch.undo()
    torch.testing.assert_close(ours.cpu(), ORCA()(state), atol=ATOL, rtol=0)
