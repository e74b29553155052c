"""A D4RL-layout walker2d file is scored on the v2–v4 walker model, and
``experiments.train`` says so in ``config.json`` (the program end to end is a slow case; the
other sources' simulators are tested in-process in test_data_sources.py,
test_data_minari.py and test_collect.py)."""

import json

import numpy as np
import pytest

from mimoq_jax.data import open_dataset, write_d4rl
from tests.conftest import TINY, run_train


def walker_file(path, **attrs):
    rng = np.random.default_rng(0)
    n = 300
    data = {"observations": rng.normal(size=(n, 17)).astype(np.float32),
            "actions": rng.uniform(-1, 1, (n, 6)).astype(np.float32),
            "rewards": rng.normal(size=n).astype(np.float32),
            "next_observations": rng.normal(size=(n, 17)).astype(np.float32),
            "terminals": np.zeros(n, bool), "timeouts": np.zeros(n, bool)}
    write_d4rl(path, data, attrs=attrs)
    return path


V2_V4 = {"gym_id": "Walker2d-v5", "description": "Walker2d-v5 with the v2–v4 walker2d.xml"}


def test_a_walker2d_d4rl_file_is_scored_on_the_v2_v4_model_and_a_v5_file_on_v5s(tmp_path):
    env = open_dataset("walker2d-medium",
                       path=walker_file(tmp_path / "walker2d_medium-v2.hdf5")).eval_env.record()
    assert {k: env[k] for k in V2_V4} == V2_V4
    assert env["kwargs"]["xml_file"].endswith("/walker2d.xml")
    v5 = open_dataset("walker2d-medium", path=walker_file(tmp_path / "v5.hdf5",
                                                          env_id="Walker2d-v5"))
    assert v5.eval_env.record() == {"gym_id": "Walker2d-v5", "kwargs": {},
                                    "description": "Walker2d-v5 with its default "
                                                   "walker2d_v5.xml"}


@pytest.mark.slow  # a subprocess run; the record it writes is the one checked above
def test_walker2d_d4rl_file_scored_on_the_v2_v4_model(tmp_path):
    path = walker_file(tmp_path / "walker2d_medium-v2.hdf5")
    out = tmp_path / "run"
    proc = run_train("--env=walker2d-medium", f"--dataset={path}", "--steps=10",
                     "--log_every=10", "--eval_every=10", "--checkpoint_every=0",
                     f"--out={out}", *TINY)
    assert proc.returncode == 0, proc.stderr[-3000:]
    config = json.loads((out / "config.json").read_text())
    identity = config["identity"]
    env = identity["evaluation"]["env"]
    assert env["gym_id"] == "Walker2d-v5" and env["kwargs"]["xml_file"].endswith("/walker2d.xml")
    assert env["description"] == "Walker2d-v5 with the v2–v4 walker2d.xml"
    assert identity["source"] == "file" and identity["data"]["rows"] == 300
    # the same record a v5-made file gets, but with v5's own model
    v5 = open_dataset("walker2d-medium", path=walker_file(tmp_path / "v5.hdf5",
                                                          env_id="Walker2d-v5"))
    assert v5.eval_env.record() == {"gym_id": "Walker2d-v5", "kwargs": {},
                                    "description": "Walker2d-v5 with its default "
                                                   "walker2d_v5.xml"}
