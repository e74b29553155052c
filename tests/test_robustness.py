"""The program under signals: SIGKILL then the same command resumes bit-identically
(``slow``: two runs of the program and one in process), and SIGTERM / Ctrl-C (twice) end
in a readable checkpoint and exit 130 (a generous deadline only catches a hang; how fast
is not asserted on a shared machine). (The loop's own stop, divergence and
corrupt-checkpoint behaviour is tested in process, in test_training_loop.)"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mimoq_jax.checkpoint import CheckpointManager, load_checkpoint
from mimoq_jax.config import Config, preset_for
from mimoq_jax.algorithms import make_agent
from mimoq_jax.data import open_dataset
from mimoq_jax.run import RunFolder
from mimoq_jax.training import LoopOptions, train
from tests.conftest import REPO, TINY, run_train

STEPS = 1200


def _args(data, out, *extra):
    return ["--env=hopper-random", f"--dataset={data}", "--seeds=2", f"--steps={STEPS}",
            "--eval_every=300", "--checkpoint_every=100", "--status_seconds=0",
            f"--out={out}", *TINY, *extra]


def _popen(args):
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    return subprocess.Popen([sys.executable, "-m", "experiments.train", *args], cwd=REPO,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def _records(out: Path) -> dict[str, list[dict]]:
    """Evaluation and training records less the fields that measure time: chunks are
    cut by time, the records by steps."""
    return {name: [{k: v for k, v in json.loads(line).items()
                    if k not in ("wall_time", "updates_per_s")}
                   for line in (out / name).read_text().splitlines()]
            for name in ("metrics.jsonl", "train.jsonl")}


def _leaves(out: Path, step: int) -> list[np.ndarray]:
    with np.load(CheckpointManager(out / "checkpoints").path(step)) as f:
        return [f[k] for k in sorted(f.files) if k.startswith("leaf_")]


@pytest.mark.slow
def test_sigkill_then_the_same_command_resumes_as_if_never_killed(hopper_file, tmp_path):
    # The uninterrupted run, in process, with the settings the flags give: the default
    # preset for hopper-random under the flags the command names.
    cfg = dataclasses.replace(Config(), **{
        **preset_for("mimoq", "random", "hopper"), "num_members": 2,
        "hidden_dims": (16, 16), "actor_hidden_dims": (16, 16), "batch_size": 32})
    opts = LoopOptions(seeds=2, steps=STEPS, eval_every=300, eval_episodes=1,
                       max_episode_steps=20, checkpoint_every=STEPS)
    reference = tmp_path / "reference"
    train(make_agent(cfg, 11, 3), open_dataset("hopper-random", path=hopper_file), [{}],
          opts, RunFolder(reference))

    out = tmp_path / "killed"
    proc = _popen(_args(hopper_file, out))
    ckpts, deadline = CheckpointManager(out / "checkpoints"), time.time() + 240
    while not (ckpts.steps() and ckpts.steps()[0] >= 400):
        assert proc.poll() is None and time.time() < deadline, proc.communicate()
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert STEPS not in ckpts.steps(), "the run finished before the kill"
    for line in (out / "metrics.jsonl").read_text().splitlines():
        json.loads(line)  # every completed record is readable after the kill
    resumed = run_train(*_args(hopper_file, out))
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "resuming" in resumed.stderr
    assert _records(out) == _records(reference)
    for a, b in zip(_leaves(out, STEPS), _leaves(reference, STEPS), strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.slow  # a subprocess run; the in-process stop is test_training_loop's
def test_sigterm_then_ctrl_c_checkpoint_and_exit_within_seconds(hopper_file, tmp_path):
    out = tmp_path / "interrupted"
    proc = _popen(_args(hopper_file, out, "--checkpoint_every=0", "--steps=10000000"))
    while not proc.stdout.readline().startswith("step "):  # training has started
        assert proc.poll() is None, proc.communicate()
    proc.send_signal(signal.SIGTERM)
    time.sleep(0.05)
    proc.send_signal(signal.SIGINT)  # a second signal while it checkpoints
    _, err = proc.communicate(timeout=300)  # catches a hang only
    assert proc.returncode == 130, err
    assert "newest checkpoint at step" in err and "Traceback" not in err
    steps = CheckpointManager(out / "checkpoints").steps()
    assert len(steps) == 1 and steps[0] > 0
    template = _leaves(out, steps[0])
    _, extra = load_checkpoint(CheckpointManager(out / "checkpoints").path(steps[0]), template)
    assert extra["step"] == steps[0]
