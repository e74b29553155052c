"""One run, one folder, true records: a run folder is held by one process at a time; the
records are the same for any chunk schedule and across a resume; every file is strict
JSON; the loop's start-up and stop say what happened. All in process, tiny agents."""

from __future__ import annotations

import dataclasses
import os
import threading
import zipfile
from pathlib import Path

import numpy as np
import pytest

from mimoq_jax import chunks, records, strict_json, windows
from mimoq_jax.algorithms import make_agent
from mimoq_jax.config import Config
from mimoq_jax.data import open_dataset
from mimoq_jax.run import FolderBusy, RunFolder
from mimoq_jax.training import LoopOptions, notice_if_slow, train
from tests.conftest import Collect

TINY = Config(num_members=2, hidden_dims=(16, 16), actor_hidden_dims=(16, 16), batch_size=32)
# Record windows (50 steps) longer than the chunks, and cut differently by each schedule.
OPTS = LoopOptions(seeds=2, steps=300, eval_every=100, eval_episodes=1, max_episode_steps=20,
                   record_every=50, chunk_steps=64, status_seconds=0.0)
TIME_FIELDS = ("wall_time", "updates_per_s")


@pytest.fixture(scope="module")
def dataset(hopper_file):
    return open_dataset("hopper-random", path=hopper_file)


def agent():
    return make_agent(TINY, 11, 3)


def record_files(folder: RunFolder) -> dict[str, list[dict]]:
    """Both record files, less the fields that measure time."""
    return {p.name: [{k: v for k, v in r.items() if k not in TIME_FIELDS}
                     for r in records.read_jsonl(p)]
            for p in (folder.eval_path, folder.train_path)}


def final_leaves(folder: RunFolder) -> list[np.ndarray]:
    with np.load(folder.checkpoints.path(folder.checkpoints.steps()[0])) as f:
        return [f[k] for k in sorted(f.files) if k.startswith("leaf_")]


# ----------------------------------------------------------------- one process per folder


def folder_files(path: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(path)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in path.rglob("*")}


def test_a_second_run_folder_is_refused_naming_the_holder(dataset, tmp_path):
    first = RunFolder(tmp_path / "run")
    first.open({"a": 1}, {})
    before = folder_files(first.path)
    busy = rf"in use by another run \(pid {os.getpid()} on [^,]+, started 20"
    with pytest.raises(FolderBusy, match=busy):
        RunFolder(tmp_path / "run").check_usable()  # what the program asks first
    with pytest.raises(FolderBusy, match=busy):
        train(agent(), dataset, [{}], OPTS, RunFolder(tmp_path / "run"))
    assert folder_files(first.path) == before  # nothing read into, nothing written
    first.close()
    with RunFolder(tmp_path / "run") as second:  # free again once the holder lets go
        second.open({"a": 1}, {})


def test_a_lock_file_nobody_holds_does_not_block(tmp_path):
    """A holder killed with SIGKILL leaves its lock file (the kernel drops the flock)."""
    path = tmp_path / "run"
    path.mkdir()
    (path / records.LOCK_FILE).write_text('{"pid": 99999999, "host": "gone"}\n')
    with RunFolder(path) as folder:
        folder.open({"a": 1}, {})
        holder = strict_json.loads((path / records.LOCK_FILE).read_text())
        assert holder["pid"] == os.getpid()
    RunFolder(path).check_usable()


def test_starting_over_leaves_no_checkpoint_and_nothing_set_aside(tmp_path):
    """``--noresume``: the replaced run's checkpoints, the ones set aside as corrupt and
    its records are gone; a file of the user's beside them stays."""
    with RunFolder(tmp_path / "run") as folder:
        folder.open({"a": 1}, {})
        ckpt = folder.path / records.CHECKPOINT_DIR
        ckpt.mkdir()
        for name in ("ckpt_0000000010.npz", "ckpt_0000000020.npz",
                     "ckpt_0000000030.npz.corrupt", "notes.txt"):
            (ckpt / name).write_bytes(b"x")
        folder.train_path.write_text('{"step": 10}\n')
        folder.start_fresh()
        assert sorted(p.name for p in ckpt.iterdir()) == ["notes.txt"]
        assert not folder.train_path.exists()


def test_train_gives_the_folder_back_when_it_ends(dataset, tmp_path):
    opts = dataclasses.replace(OPTS, seeds=1, steps=20, eval_episodes=0)
    train(agent(), dataset, [{}], opts, RunFolder(tmp_path / "run"))
    with pytest.raises(chunks.Interrupted):  # ... and when it is stopped
        stop = chunks.StopRequest()
        stop.set("SIGTERM")
        train(agent(), dataset, [{}], dataclasses.replace(opts, steps=40),
              RunFolder(tmp_path / "run"), stop=stop)
    RunFolder(tmp_path / "run").check_usable()


# ----------------------------------------------------------------- records by steps


def test_records_are_the_same_for_any_chunk_schedule_and_across_a_resume(dataset, tmp_path):
    reference = RunFolder(tmp_path / "chunks64")
    train(agent(), dataset, [{}], OPTS, reference)
    want = record_files(reference)
    assert [r["step"] for r in want[records.TRAIN_FILE][::2]] == list(range(50, 301, 50))
    # train/* of an evaluation: the 100 steps since the previous one, not the last chunk
    assert [r["step"] for r in want[records.EVAL_FILE][::2]] == [100, 200, 300]

    other = RunFolder(tmp_path / "chunks16")  # other cuts: 16-step chunks, checkpoints
    train(agent(), dataset, [{}], dataclasses.replace(OPTS, chunk_steps=16,
                                                      checkpoint_every=70), other)
    assert record_files(other) == want

    # Stopped mid-window (the windows so far go into the checkpoint), resumed with
    # another chunk size.
    stopped = RunFolder(tmp_path / "stopped")
    stop = chunks.StopRequest()
    stop_at = Collect(on_status=lambda s: stop.set("SIGTERM") if s.step >= 120 else None)
    with pytest.raises(chunks.Interrupted) as e:
        train(agent(), dataset, [{}], dataclasses.replace(OPTS, chunk_steps=32), stopped,
              stop_at, stop)
    assert e.value.step % 50 and e.value.checkpoint_step == e.value.step
    train(agent(), dataset, [{}], OPTS, stopped)
    assert record_files(stopped) == want

    # Killed after a mid-window checkpoint (280): its records past it are written again.
    killed = RunFolder(tmp_path / "killed")
    train(agent(), dataset, [{}], dataclasses.replace(OPTS, checkpoint_every=140), killed)
    killed.checkpoints.path(300).unlink()
    reporter = Collect()
    train(agent(), dataset, [{}], OPTS, killed, reporter)
    assert "resuming" in " ".join(reporter.messages) and "from step 280" in " ".join(
        reporter.messages)
    assert record_files(killed) == want

    for folder in (other, stopped, killed):
        for a, b in zip(final_leaves(folder), final_leaves(reference), strict=True):
            np.testing.assert_array_equal(a, b)


def test_window_sums_in_step_order_for_any_cut():
    rng = np.random.default_rng(0)
    rows, steps = 3, 37
    per_step = {"critic_loss": rng.normal(size=(rows, steps)).astype(np.float32),
                "q_abs_max": rng.uniform(size=(rows, steps)).astype(np.float32),
                "actor_loss": rng.normal(size=(rows, steps)).astype(np.float32),
                "policy_updated": np.tile(np.array([1, 0], np.float32), 19)[None, :steps]
                .repeat(rows, 0),
                "nonfinite": (rng.uniform(size=(rows, steps)) < 0.1).astype(np.float32),
                "q_heads": rng.normal(size=(rows, steps, 2)).astype(np.float32)}

    def cut(lengths):
        w, start = windows.Window(), 0
        for n in lengths:  # each chunk padded past its n steps, as a chunk executable is
            chunk = {k: np.concatenate([v[:, start:start + n], np.full_like(
                v[:, :5], 7.0)], axis=1) for k, v in per_step.items()}
            w, start = windows.add(w, chunk, n), start + n
        return windows.means(w)

    whole = cut([steps])
    for lengths in ([1] * steps, [16, 16, 5], [10, 27]):
        got = cut(lengths)
        for k in whole:  # bit-identical, not merely close
            np.testing.assert_array_equal(got[k], whole[k], err_msg=k)
    # ... and it is a mean, a max, and for an actor metric a mean over the actor's steps
    ran = per_step["policy_updated"] == 1
    for row in range(rows):
        np.testing.assert_allclose(whole["critic_loss"][row],
                                   per_step["critic_loss"][row].mean(), rtol=1e-5)
        np.testing.assert_allclose(whole["q_abs_max"][row], per_step["q_abs_max"][row].max())
        np.testing.assert_allclose(whole["actor_loss"][row],
                                   per_step["actor_loss"][row][ran[row]].mean(), rtol=1e-5)
    np.testing.assert_allclose(whole["q_heads"], per_step["q_heads"].mean(1), rtol=1e-5)
    np.testing.assert_array_equal(whole["nonfinite"], per_step["nonfinite"].sum(1))
    # through a checkpoint's arrays and back
    w = windows.add(windows.Window(), per_step, steps)
    back = windows.from_arrays(windows.to_arrays(w, "train"), "train")
    assert back.steps == w.steps and back.totals.keys() == w.totals.keys()
    assert windows.from_arrays({}, "train") is None


def test_chunks_never_exceed_the_shortest_interval():
    assert chunks.size_cap((100, 10, 0, 0)) == 16
    assert chunks.size_cap((2500, 250, 5000, 0)) == 256
    assert chunks.size_cap((0, 0)) == max(chunks.CHUNK_SIZES)


# ----------------------------------------------------------------- strict JSON


def test_every_file_a_run_writes_is_strict_json(dataset, tmp_path):
    """A run with a diverging row (NaN scores, returns, losses) and a rate not yet
    measured: every number that is not finite is written as null."""
    opts = dataclasses.replace(OPTS, seeds=1, steps=192, eval_every=96, q_divergence=1000.0,
                               checkpoint_every=96)
    folder = RunFolder(tmp_path / "run")
    train(agent(), dataset, [{"critic_lr": 3e-4}, {"critic_lr": 50.0}], opts, folder)
    files = [p for p in folder.path.rglob("*") if p.is_file()]
    assert {p.name for p in files} >= {records.CONFIG_FILE, records.EVAL_FILE,
                                       records.TRAIN_FILE, records.SUMMARY_FILE,
                                       records.LOCK_FILE}
    nulls = 0
    for path in files:
        if path.suffix == ".npz":  # a checkpoint's own JSON record
            with zipfile.ZipFile(path) as z, np.load(path) as f:
                assert "extra_json.npy" in z.namelist()
                strict_json.loads(bytes(f["extra_json"]).decode())
            continue
        text = path.read_text()
        lines = text.splitlines() if path.suffix == ".jsonl" else [text]
        for line in lines:
            strict_json.loads(line)  # raises on a bare NaN / Infinity
        nulls += text.count("null")
    assert nulls > 0  # the diverged row's score and return are there, as null
    broken = [r for r in records.read_jsonl(folder.eval_path) if r["row"] == 1]
    assert broken[-1]["diverged"] and broken[-1]["normalized_score"] is None


def test_strict_json_writes_null_for_what_is_not_a_number():
    assert strict_json.dumps({"a": float("nan"), "b": [np.float32(np.inf), 1.5],
                              "c": np.int64(3)}) == '{"a": null, "b": [null, 1.5], "c": 3}'
    with pytest.raises(ValueError, match="bare NaN"):
        strict_json.loads('{"a": NaN}')


# ----------------------------------------------------------------- what the loop says


def test_a_slow_start_up_is_announced_and_a_quick_one_is_not():
    said: list[str] = []
    heard = threading.Event()

    def say(text):
        said.append(text)
        heard.set()

    # The block waits for the notice (a deadline only catches a hang), so the test does
    # not depend on how promptly a loaded machine runs the timer thread.
    with notice_if_slow(say, "building 1000 agent(s) ...", 0.05):
        assert heard.wait(120)
    with notice_if_slow(say, "never", 600.0):
        pass
    assert said == ["building 1000 agent(s) ..."]


def test_a_stop_before_the_loop_runs_exits_at_once_and_in_the_loop_asks_it():
    stop = chunks.StopRequest()
    with pytest.raises(KeyboardInterrupt):
        stop.request("SIGINT")  # start-up: nothing to checkpoint, so no waiting
    stop.request("SIGINT")  # a second signal only repeats the request
    armed = chunks.StopRequest()
    armed.armed = True
    armed.request("SIGTERM")
    assert armed and armed.reason == "SIGTERM"


def test_the_status_line_before_a_rate_says_measuring(dataset, tmp_path):
    from experiments.train_report import status_line
    reporter = Collect()
    # One chunk that compiles and ends the run: its status line has no measured rate.
    train(agent(), dataset, [{}], dataclasses.replace(OPTS, seeds=1, steps=40,
                                                      eval_episodes=0), RunFolder(
        tmp_path / "run"), reporter)
    first = reporter.statuses[0]
    assert first.updates_per_s is None and first.eta_seconds is None
    line = status_line(dataclasses.replace(first, step=20), first_rate=True)
    assert "measuring" in line and "nan" not in line and "eta" not in line
    assert first.q_start is not None and f"(start {first.q_start:.3g})" in line
    timed = dataclasses.replace(first, step=20, updates_per_s=50.0, eta_seconds=0.4)
    assert "50 upd/s" in status_line(timed) and "eta 0 s" in status_line(timed)
