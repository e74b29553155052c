"""Slow learning check (not in the default suite): ``python -m pytest -m slow``.

On a Hopper-v5 dataset of uniformly random actions (~200k transitions, made here), two
seeds of MIMO-Q (K = 10, tile) must end at least 5 normalised points above the normalised
return of the data's own episodes. Budget: under 30 minutes on the 2-core CI machine, which
is why the nets are 2 x 256 here (the paper's 3 x 256 costs about 1.6x more per step).
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mimoq_jax.data import dataset_returns, normalized_score, write_d4rl
from tests.random_data import random_action_dataset

STEPS = int(os.environ.get("MIMOQ_LEARNING_STEPS", 15_000))


@pytest.mark.slow
def test_mimoq_learns_beyond_random_hopper_data(tmp_path: Path):
    data = random_action_dataset("Hopper-v5", 200_000, seed=0)
    path = tmp_path / "hopper_random_uniform.hdf5"
    write_d4rl(path, data)
    data_score = float(np.mean(normalized_score("hopper", dataset_returns(data))))
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "experiments.train", "--env=hopper-random",
           f"--dataset={path}", "--seeds=2", "--K=10", "--batching=tile", "--beta=0",
           "--hidden=256,256", "--actor_hidden=256,256",
           f"--steps={STEPS}", f"--eval_every={STEPS // 6}", f"--log_every={STEPS // 30}",
           "--checkpoint_every=0", "--eval_episodes=10", f"--out={out}"]
    subprocess.run(cmd, check=True, cwd=Path(__file__).resolve().parents[1])
    summary = json.loads((out / "summary.json").read_text())
    score = summary["runs"][0]["score_mean"]
    report = {"data_score": data_score, "final_score": score, "steps": STEPS,
              "per_seed": summary["runs"][0]["scores"], "command": " ".join(cmd[1:])}
    print(json.dumps(report))
    Path(os.environ.get("MIMOQ_LEARNING_REPORT", tmp_path / "report.json")).write_text(
        json.dumps(report, indent=2))
    assert score >= data_score + 5.0, report
