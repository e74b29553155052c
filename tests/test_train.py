"""End-to-end runs of ``experiments.train`` and its refusals of bad input."""

import json

import h5py
import numpy as np
import pytest

from experiments.random_dataset import random_action_dataset
from tests.conftest import TINY, run_train


def read_records(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_train_end_to_end_two_seeds(hopper_file, tmp_path):
    out = tmp_path / "run"
    proc = run_train("--env=hopper-random", f"--dataset={hopper_file}", "--seeds=2",
                     "--steps=300", "--log_every=100", "--eval_every=100",
                     "--checkpoint_every=0", f"--out={out}", *TINY)
    assert proc.returncode == 0, proc.stderr
    config = json.loads((out / "config.json").read_text())
    assert config["config"]["num_members"] == 2 and config["seeds"] == 2
    records = read_records(out / "metrics.jsonl")
    assert [(r["step"], r["seed_index"]) for r in records] == [
        (s, i) for s in (100, 200, 300) for i in (0, 1)]
    for r in records:
        assert np.isfinite(r["normalized_score"]) and len(r["returns"]) == 1
        assert np.isfinite(r["train/critic_loss"]) and np.isfinite(r["diag/q_data_spread"])
    # different seeds learn different agents
    last = [r for r in records if r["step"] == 300]
    assert last[0]["train/critic_loss"] != last[1]["train/critic_loss"]
    assert "step 300/300" in proc.stdout and "upd/s" in proc.stdout
    assert "final normalised scores" in proc.stdout


def _write(path, **overrides):
    data = random_action_dataset("Hopper-v5", 200, seed=1)
    data.update(overrides)
    with h5py.File(path, "w") as f:
        for key, value in data.items():
            if value is not None:
                f[key] = value
    return path


@pytest.mark.parametrize("case,expect", [
    ("missing_key", "missing key 'rewards'"),
    ("length", "length"),
    ("nan", "nan"),
    ("obs_size", "11"),
    ("not_hdf5", "hdf5"),
])
def test_bad_dataset_one_line_error(tmp_path, case, expect):
    path = tmp_path / f"{case}.hdf5"
    env = "hopper-random"
    if case == "missing_key":
        _write(path, rewards=None)
    elif case == "length":
        _write(path, rewards=np.zeros(150, np.float32))
    elif case == "nan":
        obs = random_action_dataset("Hopper-v5", 200, seed=1)["observations"]
        obs[5, 2] = np.nan
        _write(path, observations=obs)
    elif case == "obs_size":
        _write(path)
        env = "halfcheetah-random"  # a Hopper file (obs 11) for HalfCheetah (obs 17)
    else:
        path.write_text("this is not an hdf5 file\n")
    proc = run_train(f"--env={env}", f"--dataset={path}", "--steps=10", *TINY)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:"), proc.stderr
    assert str(path.name) in lines[0] and expect.lower() in lines[0].lower(), lines[0]
    assert "Traceback" not in proc.stderr


def test_missing_dataset_says_where_it_looked(tmp_path):
    proc = run_train("--env=walker2d-expert", "--nodownload", "--steps=10", *TINY,
                     env={"D4RL_DATASET_DIR": str(tmp_path)})
    assert proc.returncode == 2
    assert str(tmp_path) in proc.stderr and "walker2d_expert-v2.hdf5" in proc.stderr
    assert "experiments.collect" in proc.stderr and "Traceback" not in proc.stderr


def test_verbosity_shows_traceback(tmp_path):
    path = tmp_path / "bad.hdf5"
    path.write_text("nope")
    proc = run_train("--env=hopper-random", f"--dataset={path}", "--verbosity=1", *TINY)
    assert proc.returncode != 0 and "Traceback" in proc.stderr
