"""Multi-process training under torchrun: rank split and seeds, rsl-rl's gradient averaging on gloo,
rank-0-only files, resume, Ctrl-C and errors.

The 2-rank runs are one torchrun launch of ``tests/distributed_worker.py`` (``slow``: two processes
importing torch on a 2-core machine take ~20 s); the fast tests check the pieces one process can.

Why the 2-rank run is compared with a 1-rank run of the *per-rank* batch on the *same* data: a
world batch draws all its worlds from one generator in batch-sized calls, so the B/2-world batches
of seeds s and s + 1 are not the halves of any B-world batch, and PPO's updates on different
worlds and noise agree only loosely (cosine ~0.3 after 3 tiny iterations). With every rank seeded
alike, each rank holds the 1-rank run's data; rsl-rl's averaged gradients, all-reduced normaliser
moments and KL then reproduce the 1-rank run up to float32 rounding of the reduced sums (~1e-7,
seen 2e-7 after 3 iterations; a missing or doubled reduction, or a rank-dependent step, is 1e-3 or
more), hence atol 1e-5. The real split (seed + rank) is checked for what is exact: identical ranks,
each rank its own worlds, and the 1-rank run's sample count for the same total ``num_envs``.
"""

import dataclasses
import glob
import os
import re
import signal
import subprocess
import sys

import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import marl_crowd.training as training
from marl_crowd import vec_env
from marl_crowd.distributed import Launch, current_launch, rank_device, rank_num_envs, rank_seed, rank_threads

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TORCHRUN = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
TINY = [
    "--method",
    "ppo",
    "--num-envs",
    "32",
    "--steps-per-env",
    "8",
    "--num-pedestrians",
    "4",
    "--hidden-dims",
    "16",
    "--num-learning-epochs",
    "2",
    "--num-mini-batches",
    "1",
]
ENV = {**os.environ, "PYTHONPATH": ROOT, "PYTHONUNBUFFERED": "1", "MARL_CROWD_THREADS": "auto"}
NETWORKS = ("actor_state_dict", "critic_state_dict")


@pytest.fixture(scope="module")
def two_ranks(tmp_path_factory):
    """(output directory, stdout, [rank 0's, rank 1's results]) of tests/distributed_worker.py on 2 ranks."""
    out = tmp_path_factory.mktemp("two_ranks")
    done = subprocess.run(
        [*TORCHRUN, os.path.join(ROOT, "tests", "distributed_worker.py"), str(out), *TINY],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=ENV,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-4000:]
    return out, done.stdout, [torch.load(out / f"rank{rank}.pt", weights_only=False) for rank in (0, 1)]


def one_rank(cfg: training.TrainConfig, iterations: int = 3) -> dict:
    runner, _ = training.make_runner(cfg)
    runner.learn(iterations)
    return runner.alg.save()


def assert_same_state(got: dict, expected: dict, atol: float = 0.0) -> None:
    for key in NETWORKS:
        torch.testing.assert_close(got[key], expected[key], rtol=0, atol=atol)
    torch.testing.assert_close(
        got["optimizer_state_dict"]["state"], expected["optimizer_state_dict"]["state"], rtol=0, atol=atol
    )


@pytest.mark.slow
def test_ranks_keep_identical_parameters(two_ranks):
    _, _, (rank0, rank1) = two_ranks
    for run in ("ranks", "same_seed", "resumed"):
        assert_same_state(rank0[run], rank1[run])  # bit for bit, optimizer state included
        assert rank0[run]["learning_rate"] == rank1[run]["learning_rate"]
        assert rank0[run]["threads"] == rank1[run]["threads"] == rank_threads(Launch(2, 0, 0, 2))  # CPUs split


@pytest.mark.slow
def test_each_rank_steps_its_share_in_its_own_worlds(two_ranks):
    out, _, ranks = two_ranks
    cfg = training.load_config(str(out / "run"))
    for rank, result in enumerate(ranks):
        assert result["ranks"]["num_envs"] == cfg.num_envs // 2
        own = vec_env(cfg.num_envs // 2, seed=cfg.seed + rank, config=cfg.world_config).get_observations()["policy"]
        torch.testing.assert_close(result["ranks"]["first_observations"], own, rtol=0, atol=0)
    assert not torch.equal(ranks[0]["ranks"]["first_observations"], ranks[1]["ranks"]["first_observations"])
    # the script's run is this training: same seeds, same steps
    assert_same_state(training.read_checkpoint(str(out / "run" / "model_2.pt")), ranks[0]["ranks"])


@pytest.mark.slow
def test_two_ranks_match_one_rank(two_ranks):
    out, _, (rank0, _) = two_ranks
    cfg = training.load_config(str(out / "run"))
    same_data = one_rank(dataclasses.replace(cfg, num_envs=cfg.num_envs // 2))  # what each rank held
    got = rank0["same_seed"]
    for key in NETWORKS:
        floats = {name: value for name, value in got[key].items() if value.is_floating_point()}
        torch.testing.assert_close(floats, {name: same_data[key][name] for name in floats}, rtol=0, atol=1e-5)
        # the normalisers counted both ranks' samples: twice the data of one
        assert got[key]["obs_normalizer.count"] == 2 * same_data[key]["obs_normalizer.count"]
    same_total = one_rank(cfg)  # num_envs is the total: the 1-rank run of the config has as many samples
    for key in NETWORKS:
        assert rank0["ranks"][key]["obs_normalizer.count"] == same_total[key]["obs_normalizer.count"]


@pytest.mark.slow
def test_only_rank_zero_writes_and_resume_goes_on(two_ranks):
    out, stdout, (rank0, rank1) = two_ranks
    run_dir = str(out / "run")
    events = sorted(glob.glob(f"{run_dir}/events.out.tfevents.*"))
    others = set(os.listdir(run_dir)) - {os.path.basename(path) for path in events}
    assert others == {"config.json", "git", "policy.pt", "last.pt", *(f"model_{i}.pt" for i in range(5))}
    assert len(events) == 2 and all(f".{rank0['pid']}." in path for path in events)  # one per session, rank 0's
    assert stdout.count("training ppo on 32 robots in 2 ranks") == 2  # printed by rank 0 only
    assert stdout.count(f"resuming from {run_dir}/model_2.pt (iteration 2)") == 1
    assert len(re.findall(r"Learning iteration \d+/", stdout)) == 5
    latest = training.read_checkpoint(os.path.join(run_dir, "model_4.pt"))
    assert latest["iter"] == 4 and rank0["resumed"]["iter"] == rank1["resumed"]["iter"] == 4
    assert_same_state(latest, rank0["resumed"])
    resumed = EventAccumulator(events[1])
    resumed.Reload()
    assert [e.step for e in resumed.Scalars("Loss/learning_rate")] == [3, 4]


@pytest.mark.slow
def test_ctrl_c_under_torchrun_saves_on_rank_zero_and_stops_every_rank(tmp_path):
    run_dir = str(tmp_path / "run")
    command = [
        *TORCHRUN,
        os.path.join(ROOT, "scripts", "train.py"),
        "--run-dir",
        run_dir,
        *TINY,
        "--iterations",
        "1000",
        "--save-interval",
        "1000",
    ]
    train = subprocess.Popen(
        command,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
        env=ENV,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        for line in train.stdout:
            if "Learning iteration 3/" in line:
                break
        train.send_signal(signal.SIGINT)  # torchrun passes it to every rank
        _, stderr = train.communicate(timeout=60)  # no rank left waiting on another
    finally:
        train.kill()
    saved = re.findall(
        r"interrupted: saved iteration (\d+) to (\S+) and \S+/policy\.pt; continue with: "
        r"torchrun --nproc_per_node 2 scripts/train\.py --resume (\S+)\n",
        stderr,
    )
    assert len(saved) == 1, stderr[-4000:]
    it, checkpoint, resume_dir = saved[0]
    assert checkpoint == f"{run_dir}/model_{it}.pt" and resume_dir == run_dir and int(it) >= 3
    assert training.read_checkpoint(checkpoint)["iter"] == int(it)
    assert not re.search(r"\[rank\d\]: Traceback", stderr), stderr[-4000:]


@pytest.mark.slow
def test_an_error_on_rank_zero_stops_the_other_ranks(tmp_path):
    os.makedirs(tmp_path / "run")
    done = subprocess.run(
        [*TORCHRUN, os.path.join(ROOT, "scripts", "train.py"), "--run-dir", str(tmp_path / "run"), *TINY],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=ENV,
        timeout=120,
    )
    assert done.returncode != 0
    assert done.stderr.count(f"train.py: error: run directory {tmp_path / 'run'} exists; pass --overwrite") == 1


def test_launch_reads_torchrun_variables(monkeypatch):
    for name in ("WORLD_SIZE", "RANK", "LOCAL_RANK", "LOCAL_WORLD_SIZE"):
        monkeypatch.delenv(name, raising=False)
    assert current_launch() == Launch(1, 0, 0, 1) and current_launch().is_main
    monkeypatch.setenv("WORLD_SIZE", "4")
    monkeypatch.setenv("RANK", "3")
    monkeypatch.setenv("LOCAL_RANK", "1")
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "2")
    launch = current_launch()
    assert launch == Launch(4, 3, 1, 2) and launch.distributed and not launch.is_main
    monkeypatch.setenv("LOCAL_RANK", "2")
    with pytest.raises(ValueError, match="inconsistent torchrun environment: .*LOCAL_RANK=2"):
        current_launch()
    monkeypatch.setenv("RANK", "x")
    with pytest.raises(ValueError, match="environment variable RANK must be an integer, got 'x'"):
        current_launch()


def test_rank_shares():
    assert rank_num_envs(512, 1, 2) == 256 and rank_num_envs(24, 3, 4) == 6
    with pytest.raises(
        ValueError,
        match=r"num_envs \(30, the total over the ranks\) must be a multiple of "
        r"WORLD_SIZE x num_robots = 4 x 1",
    ):
        rank_num_envs(30, 1, 4)
    assert [rank_seed(7, rank) for rank in range(3)] == [7, 8, 9]
    two = Launch(2, 1, 1, 2)
    assert rank_device("cpu", two) == "cpu" and rank_device("cuda", two) == "cuda:1"
    assert rank_device("cuda:3", Launch()) == "cuda:3"  # one process: the device as given
    with pytest.raises(ValueError, match="device must be 'cuda' under torchrun"):
        rank_device("cuda:0", two)
    cpus = len(os.sched_getaffinity(0))
    assert rank_threads(Launch(2, 0, 0, 2)) == max(1, cpus // 2)
    assert rank_threads(Launch(64, 0, 0, 64)) == max(1, cpus // 64)


def test_make_runner_refuses_a_batch_the_ranks_cannot_share(monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "0")
    monkeypatch.setenv("LOCAL_RANK", "0")
    with pytest.raises(ValueError, match="multiple of WORLD_SIZE x num_robots = 2 x 1"):
        training.make_runner(training.TrainConfig(method="ppo", num_envs=31))
    with pytest.raises(ValueError, match=r"num_mini_batches \(4\) must be at most each rank's batch"):
        training.make_runner(training.TrainConfig(method="ppo", num_envs=2, steps_per_env=2, num_mini_batches=4))


def test_train_script_under_torchrun_checks_input_on_rank_zero_only(monkeypatch, tmp_path, command, capsys):
    script = command("train")
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("LOCAL_RANK", "0")
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "1")  # one rank per machine: the thread budget stays as it is
    for rank in ("0", "1"):
        monkeypatch.setenv("RANK", rank)
        with pytest.raises(SystemExit) as exit_info:
            script.main(["--run-dir", str(tmp_path / "x"), "--beta-max", "1.5"])
        err = capsys.readouterr().err
        assert exit_info.value.code == 2
        assert re.search(r"TrainConfig.beta_max must be in \(0, 1\)", err) if rank == "0" else err == ""
    monkeypatch.setenv("RANK", "0")
    with pytest.raises(SystemExit) as exit_info:
        script.main(["--export", str(tmp_path)])
    assert exit_info.value.code == 2 and "--export writes one file: run it without torchrun" in capsys.readouterr().err
    assert not os.path.exists(tmp_path / "x")
