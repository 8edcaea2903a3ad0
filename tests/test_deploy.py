"""The numpy runtime of exported policies (marl_crowd.safety.deploy): its QP against solve_qp's
backends, its numpy twins against the torch functions, and exported shipped policies against the
torch policies on observations of a world rollout."""

import glob
import math
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

import marl_crowd
from marl_crowd.safety import deploy
from marl_crowd.safety.barrier import cbf_barrier_rows, control_point, cvar_barrier_rows, polygon_input_rows
from marl_crowd.safety.cvar import cvar_coefficient
from marl_crowd.safety.filter import FilterConfig
from marl_crowd.safety.gmm import constant_velocity_gmm
from marl_crowd.safety.qp import solve_qp

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
POLICIES = os.path.join(ROOT, "docs", "reproduction", "policies")


def random_qps(seed: int, n: int = 300, rows: int = 3):
    """Random projection problems: u_nom beyond the input set, ``rows`` barrier rows of mixed scale
    whose offsets make about half of the problems infeasible, some rows padding (G = 0, h = 1)."""
    rng = np.random.default_rng(seed)
    u_nom = rng.uniform(-3, 3, (n, 2))
    G = rng.normal(size=(n, rows, 2)) * rng.choice([0.05, 1.0, 20.0], size=(n, rows, 1))
    h = rng.uniform(-2.0, 1.0, (n, rows)) * np.linalg.norm(G, axis=-1) * 1.5
    pad = rng.random((n, rows)) < 0.1
    return u_nom, np.where(pad[..., None], 0.0, G), np.where(pad, 1.0, h)


def input_set_config(input_set: str) -> dict:
    """The layer settings deploy.input_set_rows reads: the polygon (single integrator) or the box (unicycle)."""
    return {
        "robot_model": "single_integrator" if input_set == "polygon" else "unicycle",
        "input_set": input_set,
        "v_max": 1.5,
        "omega_max": math.pi / 2,
        "polygon_sides": 32,
    }


@pytest.mark.parametrize("input_set", ["polygon", "box"])
@pytest.mark.parametrize("solver", ["active_set", "piqp"])
def test_numpy_qp_matches_solve_qp(input_set, solver):
    u_nom, G, h = random_qps(seed=3)
    G_in, h_in = deploy.input_set_rows(input_set_config(input_set), len(u_nom))
    u, infeasible = deploy.solve_qp(u_nom, G, h, G_in, h_in)
    t = lambda x: torch.from_numpy(np.ascontiguousarray(x))  # noqa: E731
    if input_set == "polygon":
        ref, info = solve_qp(
            t(u_nom),
            t(np.concatenate([G_in, G], 1)),
            t(np.concatenate([h_in, h], 1)),
            solver=solver,
            return_info=True,
            hard_rows=G_in.shape[1],
        )
    else:
        bound = t(np.array([1.5, math.pi / 2]))
        ref, info = solve_qp(t(u_nom), t(G), t(h), -bound, bound, solver=solver, return_info=True)
    assert 0.2 < infeasible.mean() < 0.8  # both branches are exercised
    np.testing.assert_array_equal(infeasible, info.infeasible.numpy())
    np.testing.assert_allclose(u, ref.numpy(), atol=1e-6 if solver == "piqp" else 1e-9)


@pytest.mark.parametrize("input_set", ["polygon", "box"])
@pytest.mark.parametrize("solver", ["active_set", "piqp", "torch"])
def test_numpy_qp_with_firm_rows_matches_solve_qp_hierarchy(input_set, solver):
    """Firm rows (the walls') against solve_qp with them hard and the input set always hard: the
    three levels, including firm rows that conflict with the input set and are relaxed last."""
    u_nom, G, h = random_qps(seed=5, n=120)
    rng = np.random.default_rng(6)
    G_f = rng.normal(size=(len(u_nom), 2, 2))
    h_f = rng.uniform(-1.6, 1.0, (len(u_nom), 2)) * np.linalg.norm(G_f, axis=-1)
    G_in, h_in = deploy.input_set_rows(input_set_config(input_set), len(u_nom))
    u, infeasible = deploy.solve_qp(u_nom, G, h, G_in, h_in, G_f, h_f)
    firm_conflicts = ~np.isfinite(
        deploy._min_shared_slack(G[:, :0], h[:, :0], np.concatenate([G_in, G_f], 1), np.concatenate([h_in, h_f], 1))
    )
    assert 0.05 < firm_conflicts.mean() < 0.5 and 0.2 < infeasible.mean() < 0.9  # every level is exercised
    t = lambda x: torch.from_numpy(np.ascontiguousarray(x))  # noqa: E731
    if input_set == "polygon":
        rows = (np.concatenate([G_in, G_f, G], 1), np.concatenate([h_in, h_f, h], 1))
        bounds, always = (None, None), G_in.shape[1]
    else:
        rows, always = (np.concatenate([G_f, G], 1), np.concatenate([h_f, h], 1)), 0
        bound = t(np.array([1.5, math.pi / 2]))
        bounds = (-bound, bound)
    ref, info = solve_qp(
        t(u_nom),
        *map(t, rows),
        *bounds,
        solver=solver,
        return_info=True,
        hard_rows=always + 2,
        always_hard_rows=always,
    )
    np.testing.assert_array_equal(infeasible, info.infeasible.numpy())
    np.testing.assert_allclose(u, ref.numpy(), atol=1e-6 if solver == "piqp" else 1e-8)
    # where the firm rows are feasible with the input set, the answer keeps them
    kept = ~firm_conflicts
    assert ((np.einsum("nki,ni->nk", G_f, u) - h_f)[kept] <= 1e-8).all()


def test_numpy_qp_feasible_is_the_projection():
    """On a feasible problem the answer is the exact projection: u_nom inside stays, outside one row lands on it."""
    G_in, h_in = deploy.input_set_rows({"robot_model": "unicycle", "v_max": 1.0, "omega_max": 1.0}, 2)
    G = np.array([[[1.0, 0.0]], [[1.0, 1.0]]])
    h = np.array([[0.5], [0.0]])
    u, infeasible = deploy.solve_qp(np.array([[0.2, 0.3], [0.5, 0.5]]), G, h, G_in, h_in)
    np.testing.assert_allclose(u, [[0.2, 0.3], [0.0, 0.0]], atol=1e-12)
    assert not infeasible.any()


def test_normal_quantile_and_cvar_coefficient():
    beta = np.array([1e-6, 1e-3, 0.01, 0.1, 0.3, 0.5, 0.7, 0.999])
    np.testing.assert_allclose(
        deploy.normal_quantile(beta), torch.special.ndtri(torch.from_numpy(beta)).numpy(), rtol=1e-12, atol=1e-12
    )
    np.testing.assert_allclose(
        deploy.cvar_coefficient(beta), cvar_coefficient(torch.from_numpy(beta)).numpy(), rtol=1e-12
    )


def observations(seed: int, n: int = 64, k: int = 3) -> np.ndarray:
    """Random world-frame observations (n, 8 + 6K), obstacles near the robot, some slots empty."""
    rng = np.random.default_rng(seed)
    robot = np.concatenate(
        [rng.uniform(-5, 5, (n, 4)), rng.uniform(-1, 1, (n, 2)), rng.uniform(-3, 3, (n, 1)), np.full((n, 1), 0.3)], 1
    )
    slots = np.concatenate(
        [
            robot[:, None, :2] + rng.uniform(-2, 2, (n, k, 2)),
            rng.uniform(-1.5, 1.5, (n, k, 2)),
            rng.choice([0.4, 0.5], (n, k, 1)),
            (rng.random((n, k, 1)) < 0.8).astype(float),
        ],
        -1,
    )
    return np.concatenate([robot, slots.reshape(n, -1)], 1)


GMM = ((0.6, 0.2, 0.2), (0.1, 0.2, 0.2), 0.3)
ROBOT_GMM = ((0.6, 0.2, 0.2), (0.05, 0.1, 0.1), 0.3)


def test_cvar_barrier_rows_need_beta():
    config = FilterConfig(risk="cvar").__dict__
    layout = {"num_obstacles": 3, "frame": "world", "robot_model": "single_integrator", "robot_state_dim": 8}
    parts = deploy.split_observation(observations(seed=1), 3)
    gmm = deploy.obstacle_gmm(parts, {"layout": {**layout, "obstacle_dim": 6}, "gmm": GMM, "robot_gmm": ROBOT_GMM})
    with pytest.raises(ValueError, match=r"risk='cvar' needs beta \(N, K\)"):
        deploy.barrier_rows(parts, config, gmm, None, None, 1.5)


@pytest.mark.parametrize("robot_model", ["single_integrator", "unicycle"])
@pytest.mark.parametrize(
    "rows", [("cvar", "per_mode"), ("cvar", "smooth_max"), ("deterministic", "mean"), ("deterministic", "modes")]
)
def test_barrier_rows_match_torch(robot_model, rows):
    from marl_crowd.policies.observation import split_observation
    from marl_crowd.policies.obstacle_motion import obstacle_gmm

    risk, kind = rows
    config = FilterConfig(
        robot_model=robot_model,
        risk=risk,
        alpha=1.5,
        **({"mode_rows": kind} if risk == "cvar" else {"deterministic_rows": kind}),
    ).__dict__
    layout = {
        "num_obstacles": 3,
        "frame": "world",
        "robot_model": robot_model,
        "robot_state_dim": 8,
        "obstacle_dim": 6,
        "num_robot_obstacles": 1,
    }
    obs = observations(seed=1)
    rng = np.random.default_rng(2)
    beta, delta_r, alpha = rng.uniform(0.01, 0.15, (64, 3)), rng.uniform(0, 0.5, (64, 3)), rng.uniform(0.5, 3, (64, 3))
    parts = deploy.split_observation(obs, 3)
    gmm = deploy.obstacle_gmm(parts, {"layout": layout, "gmm": GMM, "robot_gmm": ROBOT_GMM})
    G, h = deploy.barrier_rows(parts, config, gmm, beta, delta_r, alpha)

    torch_parts = split_observation(torch.from_numpy(obs), layout)
    for name, value in parts.items():
        np.testing.assert_array_equal(value, getattr(torch_parts, name).numpy())
    torch_gmm = obstacle_gmm(torch_parts, GMM, ROBOT_GMM)
    for value, ref in zip(gmm, (torch_gmm.weights, torch_gmm.means, torch_gmm.stds), strict=True):
        np.testing.assert_allclose(value, ref.numpy(), rtol=1e-14)
    point, g = control_point(torch_parts.state, robot_model, config["lookahead"])
    common = {"robot_radius": 0.3, "alpha": torch.from_numpy(alpha), "mask": torch_parts.obstacle_mask}
    args = (point, g, torch_parts.obstacle_pos, torch_parts.obstacle_radius)
    if risk == "cvar":
        G_ref, h_ref = cvar_barrier_rows(
            *args, torch_gmm, torch.from_numpy(beta), torch.from_numpy(delta_r), mode_rows=kind, beta_max=1.0, **common
        )
    else:
        velocity = torch_gmm.mean() if kind == "mean" else torch_gmm.means
        G_ref, h_ref = cbf_barrier_rows(*args, velocity, torch.from_numpy(delta_r), **common)
    np.testing.assert_allclose(G, G_ref.numpy(), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(h, h_ref.numpy(), rtol=1e-10, atol=1e-10)


def test_polygon_rows_match_torch():
    G, h = deploy.input_set_rows(
        {"robot_model": "single_integrator", "input_set": "polygon", "v_max": 1.5, "polygon_sides": 32}, 3
    )
    G_ref, h_ref = polygon_input_rows(1.5, 32, 3, dtype=torch.float64)
    np.testing.assert_allclose(G, G_ref.numpy(), atol=1e-15)
    np.testing.assert_allclose(h, h_ref.numpy(), atol=1e-15)


def test_constant_velocity_gmm_matches_torch():
    velocity = np.random.default_rng(0).normal(size=(4, 2, 2))
    ref = constant_velocity_gmm(torch.from_numpy(velocity), *GMM)
    for value, expected in zip(
        deploy.constant_velocity_gmm(velocity, *GMM), (ref.weights, ref.means, ref.stds), strict=True
    ):
        np.testing.assert_allclose(value, expected.numpy(), rtol=1e-15)


# -- exported shipped policies ---------------------------------------------------------------------

SHIPPED = sorted(os.path.basename(path)[:-3] for path in glob.glob(os.path.join(POLICIES, "*_s0.pt")))
#: Float32 parity bound, on controls of order 1 and relative beyond (PPO's actions are unbounded and
#: reach ~15): the float32 rounding of the network itself, which onnxruntime and torch do apart --
#: the torch policy's own float32 and float64 passes differ by up to 1.7e-5 on the shipped unicycle
#: policies. The float64 test below pins the export itself to 1e-9 (docs/deploy.md, "Parity").
TOLERANCE = 5e-5


def rollout_observations(policy_file: str, batch: int = 8, steps: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """Observations (S, D) of a rollout of the torch policy and its controls (S, 2)."""
    from marl_crowd.controllers import policy_world_options

    world = marl_crowd.make_world(batch, seed=0, **policy_world_options(policy_file))
    policy = marl_crowd.make_controller(policy_file, world)
    seen, controls = [], []
    obs = world.reset()
    for _ in range(steps):
        flat = obs.reshape(-1, obs.shape[-1])
        u = policy(flat)
        seen.append(flat.numpy().copy())
        controls.append(u.double().numpy())
        result = world.step(u.reshape(obs.shape[0], obs.shape[1], 2))
        obs = world.reset(result.world_done)
    return np.concatenate(seen), np.concatenate(controls)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    from marl_crowd.policies.actors.onnx_export import export_onnx

    out = tmp_path_factory.mktemp("onnx")

    def export(name: str) -> str:
        path = str(out / f"{name}.onnx")
        if not os.path.exists(path):
            export_onnx(os.path.join(POLICIES, f"{name}.pt"), path)
        return path

    return export


@pytest.mark.parametrize("name", SHIPPED)
def test_exported_policy_matches_torch(exported, name):
    onnx_path = exported(name)
    obs, expected = rollout_observations(os.path.join(POLICIES, f"{name}.pt"))
    controls = deploy.DeployedPolicy(onnx_path)(obs)
    assert controls.shape == expected.shape
    assert np.all(np.abs(controls - expected) <= TOLERANCE * np.maximum(1.0, np.abs(expected)))


@pytest.mark.parametrize("name", [name for name in SHIPPED if not name.startswith("crowdnav")])  # see below
def test_float64_export_reproduces_the_torch_actor(exported, name, tmp_path):
    """In float64 the graph + numpy QP is the torch actor's function to rounding: what the float32
    parity above leaves is float32's, not the export's. (CrowdNav++'s attention has no float64
    export: torch's exporter rejects its float64 attention mask.)"""
    from marl_crowd.policies.actors.export import load_policy
    from marl_crowd.policies.actors.onnx_export import export_onnx

    policy_file = os.path.join(POLICIES, f"{name}.pt")
    export_onnx(policy_file, str(tmp_path / "net64.onnx"), dtype="float64")
    obs, _ = rollout_observations(policy_file, batch=4, steps=30)
    policy = load_policy(policy_file)
    policy.actor.double()
    expected = policy(torch.from_numpy(obs).double()).numpy()
    np.testing.assert_allclose(deploy.DeployedPolicy(str(tmp_path / "net64.onnx"))(obs), expected, atol=1e-9)


STANDALONE = textwrap.dedent("""
    import importlib.abc, importlib.util, sys
    import numpy as np

    class NoTorch(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in ("torch", "marl_crowd"):
                raise ModuleNotFoundError(f"No module named {{name!r}} (blocked)")

    sys.meta_path.insert(0, NoTorch())
    spec = importlib.util.spec_from_file_location("deploy", {module!r})
    deploy = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(deploy)
    controls = deploy.DeployedPolicy({onnx!r})(np.load({obs!r}))
    np.save({out!r}, controls)
""")


def test_runtime_runs_without_torch(exported, tmp_path):
    """safety/deploy.py alone, with torch and marl_crowd unimportable, gives the same controls."""
    name = "cvar_bf_unicycle_s0"
    onnx_path = exported(name)
    obs, expected = rollout_observations(os.path.join(POLICIES, f"{name}.pt"), batch=4, steps=10)
    np.save(tmp_path / "obs.npy", obs)
    code = STANDALONE.format(
        module=os.path.join(ROOT, "safety", "deploy.py"),
        onnx=onnx_path,
        obs=str(tmp_path / "obs.npy"),
        out=str(tmp_path / "u.npy"),
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    np.testing.assert_allclose(np.load(tmp_path / "u.npy"), expected, atol=TOLERANCE)


def test_deploy_doc_example_runs_without_torch(exported, tmp_path):
    """docs/deploy.md's Python block, as a robot runs it: deploy.py copied, torch unimportable."""
    doc = Path(os.path.join(ROOT, "docs", "deploy.md")).read_text(encoding="utf-8")
    example = doc.split("```python\n")[1].split("```")[0]
    (tmp_path / "deployed").mkdir()
    shutil.copy(exported("cvar_bf_unicycle_s0"), tmp_path / "deployed")
    shutil.copy(os.path.join(ROOT, "safety", "deploy.py"), tmp_path)
    code = "import sys\nsys.modules['torch'] = sys.modules['marl_crowd'] = None\n" + example
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert "[[-0.1231  1.5708]] [False]" in done.stdout  # the output the doc shows


def test_export_refuses_latent_actor_naming_the_method():
    pytest.importorskip("onnx")
    from marl_crowd.policies.actors.onnx_export import ExportError, _check_exportable

    actor = torch.nn.Module()
    actor.obs_groups, actor.mode = ["policy"], "latent"
    with pytest.raises(ExportError, match="method 'cvar_bf_latent'.*latent"):
        _check_exportable(actor, "cvar_bf_latent")


def test_export_script(tmp_path):
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    done = subprocess.run(
        [
            sys.executable,
            os.path.join(ROOT, "scripts", "export_onnx.py"),
            os.path.join(POLICIES, "ppo_single_integrator_s0.pt"),
            "--out-dir",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
    )
    assert done.returncode == 0, done.stderr
    assert os.path.exists(tmp_path / "ppo_single_integrator_s0.onnx")
    assert "ppo" in done.stdout


@pytest.mark.parametrize("method", ["cvar_bf_attn", "cvar_bf_attn_latent"])
def test_attention_actor_exports_latent_refused(exported, exported_policy, method, tmp_path):
    """The K > 1 attention actor (per-slot heads, empty slots masked out) exports like the MLP
    actors; its latent mode is refused with the method's name, not run into a mismatch."""
    from marl_crowd.policies.actors.onnx_export import ExportError, export_onnx
    from marl_crowd.training import TrainConfig

    cfg = TrainConfig(
        method=method,
        num_envs=16,
        steps_per_env=4,
        num_mini_batches=2,
        num_learning_epochs=1,
        hidden_dims=(32, 32),
        world={"num_obstacles": 4, "num_pedestrians": 8},
    )
    path, _, obs, expected = exported_policy(cfg)
    if method.endswith("latent"):
        with pytest.raises(ExportError, match=f"method '{method}'"):
            export_onnx(path, str(tmp_path / "policy.onnx"))
        return
    export_onnx(path, str(tmp_path / "policy.onnx"))
    controls = deploy.DeployedPolicy(str(tmp_path / "policy.onnx"))(obs["policy"].numpy())
    assert np.all(np.abs(controls - expected.double().numpy()) <= TOLERANCE * np.maximum(1.0, np.abs(expected.numpy())))


@pytest.mark.parametrize("robot_model", ["single_integrator", "unicycle"])
def test_deadlock_turn_twin_matches_torch(robot_model):
    from marl_crowd.safety.barrier import control_point as torch_control_point
    from marl_crowd.safety.filter import deadlock_nominal as torch_deadlock_nominal

    gen = np.random.default_rng(3)
    state = gen.uniform(-2, 2, size=(64, 3))
    u_nom = gen.uniform(-1.5, 1.5, size=(64, 2))
    u_safe = u_nom * gen.choice([0.01, 0.05, 0.5, 1.0], size=(64, 1))  # some held still, some not
    config = {"robot_model": robot_model, "lookahead": 0.2, "deadlock_turn": 0.6}
    ours = deploy.deadlock_nominal(state, config, u_nom, u_safe)
    _, g = torch_control_point(torch.from_numpy(state), robot_model, 0.2)
    theirs = torch_deadlock_nominal(torch.from_numpy(u_nom), torch.from_numpy(u_safe), g, 0.6)
    np.testing.assert_allclose(ours, theirs.numpy(), atol=1e-12)
    assert (ours != u_nom).any(axis=-1).sum() > 5 and (ours == u_nom).all(axis=-1).sum() > 5
