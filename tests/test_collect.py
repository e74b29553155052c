"""``experiments.collect`` at a tiny size: five D4RL files, their attributes, --resume, and
``experiments.train --env=hopper-medium`` finding the result in the D4RL cache folder."""

import os
import subprocess
import sys

import h5py
import numpy as np
import pytest

from mimoq_jax.data import d4rl_filename, load_d4rl
from tests.conftest import REPO, TINY, run_train

KINDS = ("random", "medium", "medium-replay", "medium-expert", "expert")
SIZE, TRAIN_STEPS, STOP = 2000, 3000, 1500
ARGS = ["--env=hopper", f"--size={SIZE}", f"--train_steps={TRAIN_STEPS}", "--warmup=500",
        "--eval_every=1000", "--eval_episodes=2", "--log_every=500",
        "--checkpoint_every=1000", "--hidden=32,32", "--batch_size=64",
        "--max_episode_steps=200", "--collect_envs=4"]
ATTRS = ("env_id", "policy_step", "evaluation_return", "normalized_score", "seed", "version",
         "command", "medium_threshold", "medium_step")


def run_collect(*args, env):
    return subprocess.run([sys.executable, "-m", "experiments.collect", *args], cwd=REPO,
                          env=env, capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    """A collect stopped half-way (--stop_after), then the same command resumed; no --out,
    so the files go to $D4RL_DATASET_DIR as they would to the D4RL cache."""
    root = tmp_path_factory.mktemp("collect")
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "D4RL_DATASET_DIR": str(root / "d4rl"),
           # both runs compile the same functions: the second one reads them from here
           "JAX_COMPILATION_CACHE_DIR": str(root / "jax_cache"),
           "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0.5"}
    first = run_collect(*ARGS, f"--stop_after={STOP}", env=env)
    assert first.returncode == 0, first.stderr[-3000:]
    files_after_stop = sorted(p.name for p in (root / "d4rl").glob("*.hdf5"))
    second = run_collect(*ARGS, env=env)
    assert second.returncode == 0, second.stderr[-3000:]
    return {"dir": root / "d4rl", "first": first.stdout, "second": second.stdout,
            "files_after_stop": files_after_stop, "env": env}


def test_stop_then_resume_continues(collected):
    assert f"stopped at step {STOP}" in collected["first"]
    assert collected["files_after_stop"] == []  # no datasets from an unfinished run
    out = collected["second"]
    assert f"resumed from step {STOP}" in out
    assert f"{STOP} -> {TRAIN_STEPS} env steps" in out
    assert "step 500/" not in out  # the first half is not trained again
    with h5py.File(collected["dir"] / d4rl_filename("hopper-expert"), "r") as f:
        assert int(f.attrs["policy_step"]) == TRAIN_STEPS


def test_five_d4rl_files_with_provenance(collected):
    rows = {}
    for kind in KINDS:
        path = collected["dir"] / d4rl_filename(f"hopper-{kind}")
        data = load_d4rl(path, obs_dim=11, act_dim=3)
        rows[kind] = data["rewards"].shape[0]
        with h5py.File(path, "r") as f:
            missing = [a for a in ATTRS if a not in f.attrs]
            assert not missing, (kind, missing)
            assert f.attrs["env_id"] == "Hopper-v5" and int(f.attrs["seed"]) == 0
            assert f.attrs["dataset"] == kind
            assert "experiments.collect" in f.attrs["command"]
            medium_step = int(f.attrs["medium_step"])
            assert 0 < medium_step <= TRAIN_STEPS
            assert sorted(f.keys()) == sorted(
                ["observations", "actions", "rewards", "next_observations", "terminals",
                 "timeouts"])
            assert f["terminals"].dtype == bool and f["observations"].dtype == np.float32
            # every episode ends on a terminal or a time-out (D4RL layout)
            assert f["terminals"][-1] or f["timeouts"][-1]
        assert np.all(np.abs(data["actions"]) <= 1.0)
    assert rows["random"] == rows["medium"] == rows["expert"] == SIZE
    assert rows["medium-expert"] == rows["medium"] + rows["expert"]
    assert 0 < rows["medium-replay"] <= min(SIZE, medium_step)
    medium = load_d4rl(collected["dir"] / d4rl_filename("hopper-medium"))
    expert = load_d4rl(collected["dir"] / d4rl_filename("hopper-expert"))
    both = load_d4rl(collected["dir"] / d4rl_filename("hopper-medium-expert"))
    np.testing.assert_array_equal(both["observations"][:SIZE], medium["observations"])
    np.testing.assert_array_equal(both["observations"][SIZE:], expert["observations"])


def test_table_printed(collected):
    out = collected["second"]
    assert "normalised" in out
    for kind in KINDS:
        assert f"hopper-{kind} " in out


def test_rerun_keeps_finished_files(collected):
    paths = [collected["dir"] / d4rl_filename(f"hopper-{k}") for k in KINDS]
    before = [p.stat().st_mtime_ns for p in paths]
    again = run_collect(*ARGS, env=collected["env"])
    assert again.returncode == 0, again.stderr[-3000:]
    assert again.stdout.count("up to date") == len(KINDS)
    assert [p.stat().st_mtime_ns for p in paths] == before


def test_train_finds_collected_data(collected, tmp_path):
    proc = run_train("--env=hopper-medium", "--steps=20", "--log_every=10",
                     "--eval_every=20", "--checkpoint_every=0", "--nodownload",
                     f"--out={tmp_path / 'run'}", *TINY,
                     env={"D4RL_DATASET_DIR": str(collected["dir"])})
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (tmp_path / "run" / "metrics.jsonl").exists()


def test_bad_flags_one_line(tmp_path):
    proc = run_collect("--env=hopper", "--size=0", f"--out={tmp_path}",
                       env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines()[-1] == "error: --size must be >= 1, got 0"


def test_replay_dataset_env_by_env_and_capped():
    from experiments.collect import complete_returns, replay_dataset
    # two envs interleaved (row t*2 + e); env e's episodes end every 3 of its steps
    n, envs = 12, 2
    t = np.arange(n) // envs
    arrays = {"observations": np.stack([np.arange(n, dtype=np.float32)] * 11, axis=1),
              "actions": np.zeros((n, 3), np.float32), "rewards": np.ones(n, np.float32),
              "next_observations": np.zeros((n, 11), np.float32),
              "terminals": (t % 3 == 2), "timeouts": np.zeros(n, bool)}
    full = replay_dataset(arrays, upto=10, num_envs=envs, cap=100)
    assert full["observations"][:, 0].tolist() == [0, 2, 4, 6, 8, 1, 3, 5, 7, 9]
    assert full["timeouts"].tolist() == [False] * 4 + [True] + [False] * 4 + [True]
    assert complete_returns(full, 1000).tolist() == [3.0, 3.0]  # the cut-off ends are left out
    capped = replay_dataset(arrays, upto=12, num_envs=envs, cap=6)
    # each stream keeps its last 3 rows, starting at an episode start (its step 3)
    assert capped["observations"][:, 0].tolist() == [6, 8, 10, 7, 9, 11]


def test_pick_medium_closest_snapshot_before_the_final():
    from experiments.collect import pick_medium
    snaps = [{"step": s, "eval_return": r} for s, r in
             [(1, 10.0), (2, 40.0), (3, 20.0), (4, 33.0), (5, 90.0)]]
    assert pick_medium(snaps, 30.0)["step"] == 4   # closest, not the first past it (2)
    assert pick_medium(snaps, 95.0)["step"] == 2   # never the final one while others exist
    assert pick_medium(snaps[:1], 5.0)["step"] == 1


def test_shipped_demo_dataset():
    import h5py
    from mimoq_jax.data import dataset_returns
    from mimoq_jax.data.demo import demo_path
    path = demo_path()
    assert path.stat().st_size < 5e6
    data = load_d4rl(path, obs_dim=11, act_dim=3)
    assert 10_000 <= data["rewards"].shape[0] <= 50_000
    assert len(dataset_returns(data)) > 10
    with h5py.File(path, "r") as f:
        assert f.attrs["command"].startswith("python -m experiments.collect --env=hopper")
        assert f.attrs["dataset"] == "medium-replay"
