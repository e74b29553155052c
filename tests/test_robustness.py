"""Long runs that survive: kill + resume, determinism, divergence, clean failure."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mimoq_jax.checkpoint import CheckpointManager
from tests.conftest import REPO, TINY, run_train

STEPS = 3000


def _args(data, out, *extra):
    return ["--env=hopper-random", f"--dataset={data}", "--seeds=2", f"--steps={STEPS}",
            "--log_every=50", "--eval_every=500", "--checkpoint_every=100",
            f"--out={out}", *TINY, *extra]


def _records(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


def _final_arrays(out: Path) -> dict:
    path = CheckpointManager(out / "checkpoints").path(STEPS)
    with np.load(path) as f:
        return {k: f[k] for k in f.files if k.startswith("leaf_")}


def _popen(args):
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    return subprocess.Popen([sys.executable, "-m", "experiments.train", *args], cwd=REPO,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def _wait_for_checkpoint(proc, out: Path, min_step: int, timeout: float = 240) -> None:
    ckpts = CheckpointManager(out / "checkpoints")
    deadline = time.time() + timeout
    while time.time() < deadline:
        steps = ckpts.steps()
        if steps and steps[0] >= min_step:
            return
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.02)
    raise AssertionError("no checkpoint in time")


@pytest.fixture(scope="module")
def reference_run(hopper_file, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("reference")
    proc = run_train(*_args(hopper_file, out))
    assert proc.returncode == 0, proc.stderr
    return out


def test_same_command_twice_gives_same_numbers(hopper_file, reference_run, tmp_path):
    proc = run_train(*_args(hopper_file, tmp_path / "again"))
    assert proc.returncode == 0, proc.stderr
    assert _records(tmp_path / "again") == _records(reference_run)
    a, b = _final_arrays(tmp_path / "again"), _final_arrays(reference_run)
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def test_sigkill_then_resume_matches_uninterrupted_run(hopper_file, reference_run, tmp_path):
    out = tmp_path / "killed"
    proc = _popen(_args(hopper_file, out))
    _wait_for_checkpoint(proc, out, min_step=600)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not CheckpointManager(out / "checkpoints").path(STEPS).exists(), "run finished"
    # every completed record is readable after the kill
    for line in (out / "metrics.jsonl").read_text().splitlines():
        json.loads(line)
    resumed = run_train(*_args(hopper_file, out))  # the same command resumes
    assert resumed.returncode == 0, resumed.stderr
    assert "resuming" in resumed.stderr
    assert _records(out) == _records(reference_run)
    a, b = _final_arrays(out), _final_arrays(reference_run)
    assert all(np.array_equal(a[k], b[k]) for k in b)


def test_corrupt_newest_checkpoint_falls_back(hopper_file, tmp_path):
    out = tmp_path / "corrupt"
    args = _args(hopper_file, out)
    args[3] = "--steps=200"
    assert run_train(*args).returncode == 0
    ckpts = CheckpointManager(out / "checkpoints")
    assert ckpts.steps() == [200, 100]  # keeps the last two
    newest = ckpts.path(200)
    newest.write_bytes(newest.read_bytes()[:1000])  # cut short
    args[3] = "--steps=300"
    proc = run_train(*args)
    assert proc.returncode == 0, proc.stderr
    assert "skipping corrupt checkpoint" in proc.stderr and "from step 100" in proc.stderr
    assert ckpts.steps() == [300, 200]


def test_ctrl_c_writes_a_checkpoint_and_exits(hopper_file, tmp_path):
    out = tmp_path / "interrupted"
    args = _args(hopper_file, out, "--checkpoint_every=1000000")
    args[3] = "--steps=1000000"
    proc = _popen(args)
    while not proc.stdout.readline().startswith("step "):  # training has started
        assert proc.poll() is None, proc.communicate()
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "last checkpoint written" in err and "Traceback" not in err
    assert CheckpointManager(out / "checkpoints").steps(), "no checkpoint written on Ctrl-C"


def test_one_seed_diverges_the_others_go_on(hopper_file, tmp_path):
    def sweep(lrs, out):
        proc = run_train("--env=hopper-random", f"--dataset={hopper_file}", "--seeds=1",
                         "--steps=400", "--log_every=50", "--eval_every=100",
                         "--checkpoint_every=0", f"--sweep_critic_lr={lrs}",
                         "--q_divergence=1000", f"--out={out}", *TINY)
        assert proc.returncode == 0, proc.stderr
        return proc, _records(out)

    proc, bad = sweep("3e-4,50", tmp_path / "bad")
    _, good = sweep("3e-4,1e-3", tmp_path / "good")
    healthy = [r for r in bad if r["row"] == 0]
    broken = [r for r in bad if r["row"] == 1]
    assert not any(r["diverged"] for r in healthy)
    assert broken[-1]["diverged"] and broken[-1]["diverged_step"] > 0
    assert all(np.isnan(r["normalized_score"]) for r in broken if r["diverged"])
    # the diverged row does not poison the healthy one: it is the same as beside a healthy row
    assert healthy == [r for r in good if r["row"] == 0]
    assert "diverged" in proc.stderr and "diverged seeds" in proc.stdout
    summary = json.loads((tmp_path / "bad" / "summary.json").read_text())
    assert summary["runs"][1]["diverged_seeds"] == [0]


@pytest.mark.parametrize("flag,message", [
    ("--K=0", "K (num_members) must be >= 1"),
    ("--gamma=1.5", "gamma must lie in (0, 1]"),
    ("--gamma=0", "gamma must lie in (0, 1]"),
    ("--beta=-1", "beta must be >= 0"),
    ("--batching=split", "divisible by K"),
    ("--env=hopper-mediocre", "valid names: halfcheetah-random"),
])
def test_bad_flags_refused_before_anything_runs(hopper_file, tmp_path, flag, message):
    out = tmp_path / "never"
    extra = ["--batch_size=30", "--K=4"] if flag == "--batching=split" else []
    proc = run_train("--env=hopper-random", f"--dataset={hopper_file}", f"--out={out}",
                     *TINY, *extra, flag)
    assert proc.returncode == 2
    assert message in proc.stderr and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    assert not out.exists()


def test_unwritable_out_is_reported(hopper_file, tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    proc = run_train("--env=hopper-random", f"--dataset={hopper_file}",
                     f"--out={blocker / 'run'}", "--steps=10", *TINY)
    assert proc.returncode == 2
    assert "error:" in proc.stderr and "Traceback" not in proc.stderr
