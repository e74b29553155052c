"""``experiments.collect`` at a tiny size: five files of its own, their attributes, --resume,
refusing foreign files, and ``--source=collected`` (and only it) finding the result."""

import dataclasses
import os
import subprocess
import sys

import h5py
import numpy as np
import pytest

from mimoq_jax.collection import CollectOptions, run_collection
from mimoq_jax.collection.datasets import pick_medium, replay_dataset
from mimoq_jax.data import dataset_returns
from mimoq_jax.data import (
    DATASETS,
    DatasetNotFound,
    ForeignFileError,
    collected_filename,
    d4rl_filename,
    load_d4rl,
    open_dataset,
)
from mimoq_jax.errors import UserError
from tests.conftest import REPO

KINDS = DATASETS
SIZE, TRAIN_STEPS, STOP, LOG_EVERY = 2000, 1000, 500, 250
ARGS = ["--env=hopper", f"--size={SIZE}", f"--train_steps={TRAIN_STEPS}", "--warmup=200",
        "--eval_every=500", "--eval_episodes=2", f"--log_every={LOG_EVERY}",
        "--checkpoint_every=500", "--hidden=32,32", "--batch_size=64",
        "--max_episode_steps=200", "--collect_envs=4"]
ATTRS = ("env_id", "policy_step", "evaluation_return", "normalized_score", "seed", "version",
         "command", "medium_threshold", "medium_step", "made_by", "collect_id")
# The same run as ARGS, in-process.
OPTS = CollectOptions(env="hopper", size=SIZE, train_steps=TRAIN_STEPS, warmup=200,
                      eval_every=500, eval_episodes=2, log_every=LOG_EVERY,
                      checkpoint_every=500, hidden=(32, 32), batch_size=64,
                      max_episode_steps=200, collect_envs=4)


def run_collect(*args, env):
    return subprocess.run([sys.executable, "-m", "experiments.collect", *args], cwd=REPO,
                          env=env, capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    """A collect stopped half-way (--stop_after), then the same command resumed; no --out,
    so the files go to the project's own folder ($MIMOQ_DATASET_DIR here)."""
    root = tmp_path_factory.mktemp("collect")
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "MIMOQ_DATASET_DIR": str(root / "own"),
           "D4RL_DATASET_DIR": str(root / "d4rl"), "HOME": str(root / "home"),
           # both runs compile the same functions: the second one reads them from here
           "JAX_COMPILATION_CACHE_DIR": str(root / "jax_cache"),
           "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0.5"}
    first = run_collect(*ARGS, f"--stop_after={STOP}", env=env)
    assert first.returncode == 0, first.stderr[-3000:]
    files_after_stop = sorted(p.name for p in (root / "own").glob("*.hdf5"))
    second = run_collect(*ARGS, env=env)
    assert second.returncode == 0, second.stderr[-3000:]
    return {"dir": root / "own", "first": first.stdout, "second": second.stdout,
            "files_after_stop": files_after_stop, "env": env, "root": root}


def test_stop_then_resume_continues(collected):
    assert f"stopped at step {STOP}" in collected["first"]
    assert collected["files_after_stop"] == []  # no datasets from an unfinished run
    out = collected["second"]
    assert f"resumed from step {STOP}" in out
    assert f"{STOP} -> {TRAIN_STEPS} env steps" in out
    assert f"step {LOG_EVERY}/" not in out  # the first half is not trained again
    with h5py.File(collected["dir"] / collected_filename("hopper-expert"), "r") as f:
        assert int(f.attrs["policy_step"]) == TRAIN_STEPS


def test_five_files_of_its_own_with_provenance(collected):
    assert sorted(p.name for p in collected["dir"].glob("*.hdf5")) == sorted(
        f"hopper-{k}-collected-v5.hdf5" for k in KINDS)
    assert not (collected["root"] / "d4rl").exists()  # nothing in D4RL's folders
    assert not (collected["root"] / "home" / ".d4rl").exists()
    rows = {}
    for kind in KINDS:
        path = collected["dir"] / collected_filename(f"hopper-{kind}")
        data = load_d4rl(path, obs_dim=11, act_dim=3)
        rows[kind] = data["rewards"].shape[0]
        with h5py.File(path, "r") as f:
            missing = [a for a in ATTRS if a not in f.attrs]
            assert not missing, (kind, missing)
            assert f.attrs["env_id"] == "Hopper-v5" and int(f.attrs["seed"]) == 0
            assert f.attrs["dataset"] == kind
            assert f.attrs["made_by"] == "mimoq-jax experiments.collect"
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
    medium = load_d4rl(collected["dir"] / collected_filename("hopper-medium"))
    expert = load_d4rl(collected["dir"] / collected_filename("hopper-expert"))
    both = load_d4rl(collected["dir"] / collected_filename("hopper-medium-expert"))
    np.testing.assert_array_equal(both["observations"][:SIZE], medium["observations"])
    np.testing.assert_array_equal(both["observations"][SIZE:], expert["observations"])


def test_table_printed(collected):
    out = collected["second"]
    assert "normalised" in out and "--source=collected" in out
    for kind in KINDS:
        assert f"hopper-{kind} " in out


def test_rerun_keeps_finished_files(collected, monkeypatch):
    # in-process, the same settings as the program run: the checkpoint is at the end
    paths = [collected["dir"] / collected_filename(f"hopper-{k}") for k in KINDS]
    before = [p.stat().st_mtime_ns for p in paths]
    lines = []
    result = run_collection(OPTS, collected["dir"], log=lines.append)
    assert sum("up to date" in line for line in lines) == len(KINDS), lines
    assert [p.stat().st_mtime_ns for p in paths] == before
    assert [r.name for r in result.rows] == [f"hopper-{k}" for k in
                                            ("random", "medium", "medium-replay", "expert",
                                             "medium-expert")]


def test_train_sources_find_it_only_as_collected(collected, monkeypatch):
    monkeypatch.setenv("MIMOQ_DATASET_DIR", str(collected["dir"]))
    monkeypatch.setenv("D4RL_DATASET_DIR", str(collected["root"] / "d4rl"))
    monkeypatch.setenv("HOME", str(collected["root"] / "home"))
    ds = open_dataset("hopper-medium", "collected")
    assert ds.source == "collected" and ds.eval_env.gym_id == "Hopper-v5"
    assert ds.eval_env.kwargs == {} and ds.identity["file_id"]
    with pytest.raises(DatasetNotFound):
        open_dataset("hopper-medium", "d4rl")  # never taken for D4RL's data


def test_foreign_file_survives_byte_identical(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    foreign = out / collected_filename("hopper-medium")
    foreign.write_bytes(b"someone else's data\n" * 100)
    before = foreign.read_bytes()
    with pytest.raises(ForeignFileError) as err:
        run_collection(dataclasses.replace(OPTS, train_steps=10), out, log=lambda _: None)
    msg = str(err.value)
    assert "\n" not in msg and str(foreign) in msg and "not written by experiments.collect" in msg
    assert foreign.read_bytes() == before
    assert sorted(p.name for p in out.iterdir()) == [foreign.name]  # refused before training
    # a real D4RL file in --out keeps its name apart: collect never writes D4RL names
    assert d4rl_filename("hopper-medium") != foreign.name


def test_bad_options_one_line():
    with pytest.raises(UserError, match=r"^--size must be >= 1, got 0$"):
        dataclasses.replace(OPTS, size=0).validate()
    with pytest.raises(UserError, match="--env is required"):
        dataclasses.replace(OPTS, env="ant").validate()


def test_replay_dataset_env_by_env_and_capped():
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
    # each stream: one 3-step episode, then its last 2 steps, cut by a time-out
    assert dataset_returns(full).tolist() == [3.0, 2.0, 3.0, 2.0]
    capped = replay_dataset(arrays, upto=12, num_envs=envs, cap=6)
    # each stream keeps its last 3 rows, starting at an episode start (its step 3)
    assert capped["observations"][:, 0].tolist() == [6, 8, 10, 7, 9, 11]


def test_pick_medium_closest_snapshot_before_the_final():
    snaps = [{"step": s, "eval_return": r} for s, r in
             [(1, 10.0), (2, 40.0), (3, 20.0), (4, 33.0), (5, 90.0)]]
    assert pick_medium(snaps, 30.0)["step"] == 4   # closest, not the first past it (2)
    assert pick_medium(snaps, 95.0)["step"] == 2   # never the final one while others exist
    assert pick_medium(snaps[:1], 5.0)["step"] == 1


def test_shipped_demo_dataset():
    import h5py
    from mimoq_jax.data.demo import demo_path
    path = demo_path()
    assert path.stat().st_size < 5e6
    data = load_d4rl(path, obs_dim=11, act_dim=3)
    assert 10_000 <= data["rewards"].shape[0] <= 50_000
    assert len(dataset_returns(data)) > 10
    with h5py.File(path, "r") as f:
        assert f.attrs["command"].startswith("python -m experiments.collect --env=hopper")
        assert f.attrs["dataset"] == "medium-replay"
