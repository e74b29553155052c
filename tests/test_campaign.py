"""Tests for the results campaign (``experiments.campaign``) and its table and curves
(``experiments.plot`` on a results root), on fake run folders written here: no training."""

from __future__ import annotations

import dataclasses
import fcntl
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from experiments import campaign_queue as cq
from experiments import plot, results
from mimoq_jax import records
from mimoq_jax.data import levels, write_d4rl

ROOT = Path(__file__).resolve().parents[1]
REF = (0.0, 100.0)  # reference returns of the fake data: a return of 50 scores 50.0


def tiny_mixed_file(path: Path) -> Path:
    """20 rows in three parts (policy 50 %, noisy 25 %, random 25 %), designed so that the
    complete episodes' mean returns are: policy 50 and 50, noisy 10, random 2 and 3; a whole
    file of 23; the last random rows end an episode, so nothing is cut off."""
    rewards = np.array([10.0] * 10 + [2.0] * 5 + [1.0] * 5, np.float32)
    ends = np.zeros(20, bool)
    ends[[4, 9, 14, 16, 19]] = True
    data = {"observations": np.zeros((20, 11), np.float32),
            "actions": np.zeros((20, 3), np.float32), "rewards": rewards,
            "next_observations": np.zeros((20, 11), np.float32),
            "terminals": ends, "timeouts": np.zeros(20, bool)}
    write_d4rl(path, data, attrs={"env_id": "Hopper-v5"})
    with h5py.File(path, "a") as f:  # as the shared files store it: a JSON string
        f.attrs["policies"] = json.dumps([["pol", 0.5], ["pol@0.5", 0.25], ["random", 0.25]])
    return path


@pytest.fixture()
def data_dir(tmp_path: Path) -> Path:
    d = tmp_path / "data"
    d.mkdir()
    tiny_mixed_file(d / "hopper-mixed.hdf5")
    shutil.copy(d / "hopper-mixed.hdf5", d / "walker2d-mixed.hdf5")
    return d


@pytest.fixture()
def layout(tmp_path: Path, data_dir: Path) -> cq.Layout:
    return cq.Layout(tmp_path / "runs", tmp_path / "results", str(data_dir))


def write_fake_run(folder: Path, data: Path, scores: dict[int, float], algo: str = "mimoq",
                   env: str = "hopper-medium-replay", budget: int | None = None,
                   members: int = 10, actor: tuple[int, ...] = (256, 256),
                   q: float | None = None) -> None:
    """A finished one-seed run folder as train leaves it, made with the records module's
    writers: ``scores`` step -> normalised score at that evaluation; ``q`` the critic's
    mean Q at every training record (none recorded when None)."""
    folder.mkdir(parents=True)
    steps = sorted(scores)
    grid, none = [{}], records.Divergence.none(1)
    records.write_json(folder / records.CONFIG_FILE, {
        "algo": algo, "env": env, "source": "file", "ref_scores": list(REF),
        "steps": budget or steps[-1],
        "identity": {"config": {"algo": algo, "num_members": members,
                                "hidden_dims": [256, 256], "actor_hidden_dims": list(actor)},
                     "data": {"path": str(data.resolve()), "sha256": "feed"},
                     "evaluation": {"env": {"gym_id": "Hopper-v5"}}, "seeds": 1}})
    with open(folder / records.EVAL_FILE, "w") as f:
        for step in steps:
            for rec in records.eval_records(step, grid, 1, np.array([[scores[step]]]),
                                            np.array([scores[step]]), none.diverged,
                                            none.step, {}, {}):
                f.write(json.dumps(rec) + "\n")
    with open(folder / records.TRAIN_FILE, "w") as f:
        for step in steps:
            for rec in records.train_records(step, 1.0, 50.0, grid, 1, none.diverged,
                                             {"critic_loss": np.array([1.0]),
                                              **({} if q is None else
                                                 {"q_mean": np.array([q])})}, {}):
                f.write(json.dumps(rec) + "\n")
    records.write_json(folder / records.SUMMARY_FILE, records.final_scores_summary(
        grid, 1, np.array([scores[steps[-1]]]), none, steps[-1]))
    (folder / records.CHECKPOINT_DIR).mkdir()
    (folder / records.CHECKPOINT_DIR / f"ckpt_{steps[-1]:010d}.npz").write_bytes(b"x")


# ------------------------------------------------------------------------ the queue


def test_queue_rows_sets_and_the_exact_command() -> None:
    runs = cq.queue(list(cq.ROWS))
    mixed_runs = sum(r.seeds_on(s) for r in cq.ROWS for s in r.sets if s in cq.MIXED)
    single_runs = sum(r.seeds_on(s) for r in cq.ROWS for s in r.sets if s not in cq.MIXED)
    # 12 rows x 2 mixed sets x 3 seeds, the earlier default's one seed on each mixed set,
    # and 2 seeds of 4 rows x 4 sets + 4 more single-policy sets.
    assert len(runs) == mixed_runs + single_runs == 12 * 2 * 3 + 2 + 2 * (4 * 4 + 4) == 114
    assert [r.key for r in runs if r.row.name == "mimoq_paper_ln"] == [
        f"mimoq_paper_ln/{s}/seed0" for s in cq.MIXED]
    # Every baseline on the mixed sets first, then the MIMO-Q rows there, then the
    # single-policy sets, PBRL last.
    phases = [cq.queue_phase(r.row, r.set_name) for r in runs]
    assert phases == sorted(phases) and runs[0].key == "bc/hopper-mixed/seed0"
    first_mimoq = next(i for i, r in enumerate(runs) if r.row.stage == "mimoq")
    assert all(r.set_name in cq.MIXED and r.row.stage == "baseline" for r in runs[:first_mimoq])
    assert {r.row.name for r in runs[:first_mimoq]} == {"bc", "td3_bc", "rebrac", "iql", "cql",
                                                        "sac_n", "edac"}
    assert runs[-1].key == "pbrl/walker2d-mixed/seed2"
    # Three seeds on a mixed set, two on a single-policy set; seed 0 on every set first.
    mimoq = [r.key for r in runs if r.row.name == "mimoq"]
    assert mimoq[:6] == [f"mimoq/{s}/seed{i}" for i in range(3) for s in cq.MIXED]
    assert mimoq[6:10] == [f"mimoq/{s}/seed0" for s in cq.SETS if s not in cq.MIXED]
    assert len(mimoq) == 6 + 8
    budgets = {r.row.name: r.row.steps for r in runs}
    assert budgets["cql"] == 50_000 and budgets["pbrl"] == 20_000 and budgets["edac"] == 100_000
    assert {r.set_name for r in runs if r.row.name == "mimoq_k1"} == {
        "hopper-mixed", "walker2d-mixed", "walker2d-trpo"}
    assert [r.key for r in runs if r.row.name == "mimoq_k10"] == [
        f"mimoq_k10/{s}/seed{i}" for i in range(3) for s in cq.MIXED]
    run = next(r for r in runs if r.key == "mimoq/hopper-mixed/seed0")
    # As the lead started it by hand: the same command resumes that folder.
    assert " ".join(cq.train_argv(run, cq.Layout())) == (
        "python -m experiments.train --env=hopper-medium-replay "
        "--dataset=../shared/data/hopper-mixed.hdf5 --seeds=1 --seed=0 --hidden=256,256 "
        "--actor_hidden=256,256 --batch_size=256 --steps=100000 --eval_every=5000 "
        "--eval_episodes=10 --checkpoint_every=10000 --status_seconds=60 "
        "--out=runs/campaign/mimoq/hopper-mixed/seed0")
    edac = next(r for r in runs if r.key == "edac/halfcheetah-trpo/seed1")
    argv = cq.train_argv(edac, cq.Layout())
    assert argv[-2:] == ["--algo=edac", "--K=10"] and "--env=halfcheetah-medium" in argv
    assert "--seed=1" in argv and "--dataset=../shared/data/halfcheetah-trpo.hdf5" in argv
    with pytest.raises(Exception, match="unknown row"):
        cq.select_rows(["mimoq", "nope"])


def run_campaign(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "experiments.campaign", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)


def test_cli_dry_run_prints_the_commands_and_refuses_missing_data(layout) -> None:
    where = [f"--data_dir={layout.data_dir}", f"--runs_dir={layout.runs}",
             f"--results_dir={layout.results}"]
    proc = run_campaign("--dry_run", "--rows=cql", "--max_runs=1", "--core=0", *where)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == (
        f"XLA_FLAGS=--xla_force_host_platform_device_count=1 taskset -c 0 python -m "
        f"experiments.train --env=hopper-medium-replay --dataset={layout.data_dir}/"
        f"hopper-mixed.hdf5 --seeds=1 --seed=0 --hidden=256,256 --actor_hidden=256,256 "
        f"--batch_size=256 --steps=50000 --eval_every=5000 --eval_episodes=10 "
        f"--checkpoint_every=10000 --status_seconds=60 --out={layout.runs}/cql/hopper-mixed/"
        f"seed0 --algo=cql >> {layout.runs}/logs/cql-hopper-mixed-seed0.log 2>&1")
    assert not layout.runs.exists()  # a dry run writes nothing
    Path(layout.data_dir, "walker2d-mixed.hdf5").unlink()
    proc = run_campaign("--dry_run", "--rows=cql", *where)
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.strip() == (f"error: {layout.data_dir}/walker2d-mixed.hdf5: no such "
                                   f"data file (--data_dir={layout.data_dir})")


def test_states_and_list(layout, data_dir) -> None:
    rows = cq.select_rows(["cql"])
    runs = {r.key: r for r in cq.queue(rows)}
    done, finished, partial, busy = (runs[f"cql/{s}/seed{i}"] for s, i in (
        ("hopper-mixed", 0), ("walker2d-mixed", 0), ("hopper-mixed", 1), ("walker2d-mixed", 1)))
    write_fake_run(done.folder(layout), data_dir / "hopper-mixed.hdf5", {10: 1.0})
    cq.publish(done, layout)
    write_fake_run(finished.folder(layout), data_dir / "walker2d-mixed.hdf5", {10: 1.0})
    ckpt = partial.folder(layout) / records.CHECKPOINT_DIR
    ckpt.mkdir(parents=True)
    (ckpt / "ckpt_0000020000.npz").write_bytes(b"x")
    busy.folder(layout).mkdir(parents=True)
    with open(busy.folder(layout) / "lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # as train holds its folder while it runs
        got = {x.run.key: x for x in cq.states(list(runs.values()), layout)}
        text = cq.list_text(list(got.values()))
    assert [got[r.key].state for r in (done, finished, partial, busy)] == [
        "done", "finished", "partial", "running"]
    assert got[partial.key].step == 20_000 and got[partial.key].steps_left == 30_000
    assert "cql          hopper-mixed         1  partial   checkpoint at step 20,000" in text
    assert text.splitlines()[-1] == ("6 runs: 1 done, 1 running, 1 finished, 1 partial, "
                                     "2 todo; 180,000 of 300,000 gradient steps left")
    md = cq.list_markdown(list(got.values()))
    assert ("| cql | `--algo=cql` | 50k | s0 done, s1 partial, s2 todo | s0 finished, "
            "s1 running, s2 todo |") in md
    # The flock released: no longer running.
    assert cq.run_state(busy, layout, {}).state == "todo"


def test_time_left_at_each_rows_measured_pace(layout, data_dir) -> None:
    runs = {r.key: r for r in cq.queue(cq.select_rows(["cql", "pbrl", "sac_n"]))}

    def train_file(path: Path, stretches: tuple[float, ...], last_step: int) -> None:
        """Records at half and all of ``last_step`` per stretch (a resume restarts the
        clock), for two lanes of one process: the second must not count twice."""
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "w") as f:
            for wall in stretches:
                for part in (0.5, 1.0):
                    for lane in (0, 1):
                        f.write(json.dumps({"step": int(last_step * part),
                                            "wall_time": wall * part + lane,
                                            "seed_index": lane}) + "\n")

    # Three done CQL runs of 50k steps took 2,000 s (a resume: 1,500 then 500), 3,000 and
    # 4,000 s of process time: a median of 0.06 s per step.
    for key, stretches in (("cql/hopper-mixed/seed0", (1500.0, 500.0)),
                           ("cql/walker2d-mixed/seed0", (3000.0,)),
                           ("cql/hopper-mixed/seed1", (4000.0,))):
        run = runs[key]
        write_fake_run(run.folder(layout), data_dir / f"{run.set_name}.hdf5", {10: 1.0})
        cq.publish(run, layout)
        train_file(run.published(layout) / records.TRAIN_FILE, stretches, 50_000)
    # A begun CQL run does not move a row that has done runs; PBRL has only a begun one:
    # 1,000 s for its first 10k steps, 0.1 s per step. SAC-N has nothing to time.
    for key, seconds in (("cql/walker2d-mixed/seed1", 100.0), ("pbrl/hopper-mixed/seed0",
                                                               1000.0)):
        folder = runs[key].folder(layout)
        ckpt = folder / records.CHECKPOINT_DIR
        ckpt.mkdir(parents=True)
        step = 20_000 if key.startswith("cql") else 10_000
        (ckpt / f"ckpt_{step:010d}.npz").write_bytes(b"x")
        train_file(folder / records.TRAIN_FILE, (seconds,), step)
    got = cq.states(list(runs.values()), layout)
    pace = cq.row_pace(got, layout)
    assert pace == {"cql": pytest.approx(0.06), "pbrl": pytest.approx(0.1)}
    # Left: CQL 30k (from its checkpoint) + 2 x 50k at 0.06 s = 7,800 s; PBRL 10k (from
    # its checkpoint) + 5 x 20k at 0.1 s = 11,000 s; 5.2 h in all.
    assert cq.totals(got, pace).endswith(
        "; ~5.2 process-hours left at the pace each row's runs went, besides 8 runs of rows "
        "not begun (sac_n)")
    assert "process-hours" not in cq.totals(got)


@pytest.mark.skipif(not Path("/proc/self/cmdline").exists(), reason="needs Linux /proc")
def test_runs_started_elsewhere_count_as_running(layout, tmp_path: Path) -> None:
    run = cq.queue(cq.select_rows(["pbrl"]))[0]
    out = run.folder(layout)
    out.mkdir(parents=True)
    # A train started by hand: no lock of ours, only its --out in its command line.
    hand = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)",
                             "-m", "experiments.train", f"--out={out}"], cwd=tmp_path)
    try:
        for _ in range(50):  # until its command line is visible
            if cq.live_trainers().get(out.resolve()) == hand.pid:
                break
            subprocess.run(["sleep", "0.1"])
        state = cq.states([run], layout)[0]
        assert (state.state, state.note) == ("running", f"pid {hand.pid}")
    finally:
        hand.kill()
        hand.wait()
    # Another runner's claim: held -> running, not claimable; its runner killed -> free.
    other = subprocess.Popen([sys.executable, "-c", "import fcntl, sys, time; "
                              f"f = open({str(run.lock(layout))!r}, 'a'); "
                              "fcntl.flock(f, fcntl.LOCK_EX); print('held', flush=True); "
                              "time.sleep(60)"], stdout=subprocess.PIPE, text=True)
    try:
        assert other.stdout.readline().strip() == "held"
        state = cq.states([run], layout)[0]
        assert (state.state, state.note) == ("running", f"pid {other.pid}")
        with cq.claimed(run, layout) as mine:
            assert not mine
    finally:
        other.kill()
        other.wait()
    assert cq.states([run], layout)[0].state == "todo"
    with cq.claimed(run, layout) as mine:
        assert mine and json.loads(run.lock(layout).read_text())["pid"] != other.pid
        assert cq.states([run], layout)[0].state == "todo"  # not busy to its own runner
    assert cq.flock_holder(run.lock(layout)) is None  # released


# ------------------------------------------------------------------- running, publishing


def test_runner_trains_publishes_and_resumes(layout, data_dir) -> None:
    """A fake train writes a finished run folder; the runner publishes its four record
    files (no checkpoints) and the run counts done; a second pass trains nothing."""
    launched = []

    def fake_train(run: cq.Run, where: cq.Layout, core: int) -> int:
        launched.append((run.key, core))
        if run.key == "cql/walker2d-mixed/seed0":
            return 2  # e.g. an unknown flag: the rest of the row must wait
        write_fake_run(run.folder(where), data_dir / f"{run.set_name}.hdf5",
                       {10: 5.0 + run.seed})
        return 0

    runs = cq.queue(cq.select_rows(["cql", "pbrl"]))
    out = cq.run_queue(runs, layout, core=0, max_runs=3, launch=fake_train, log=lambda m: None)
    assert launched == [("cql/hopper-mixed/seed0", 0), ("cql/walker2d-mixed/seed0", 0),
                        ("pbrl/hopper-mixed/seed0", 0)]
    assert out.published == ["cql/hopper-mixed/seed0", "pbrl/hopper-mixed/seed0"]
    assert out.failed == ["cql/walker2d-mixed/seed0"]
    dest = runs[0].published(layout)
    assert sorted(p.name for p in dest.iterdir()) == sorted(
        [records.CONFIG_FILE, records.EVAL_FILE, records.TRAIN_FILE, records.SUMMARY_FILE])
    for name in (records.EVAL_FILE, records.SUMMARY_FILE):
        assert (dest / name).read_bytes() == (runs[0].folder(layout) / name).read_bytes()
    assert not [p for p in dest.parent.iterdir() if p.name.startswith(".")]  # no temp left
    assert cq.flock_holder(runs[0].lock(layout)) is None
    # The data's level is stored beside the records, for tables made without the data.
    stored = json.loads((layout.results / "data_levels" / "hopper-mixed.json").read_text())
    assert [p["score"] for p in stored["parts"]] == [50.0, 10.0, 2.5]
    got = {x.run.key: x.state for x in cq.states(runs, layout)}
    assert got["cql/hopper-mixed/seed0"] == "done" and got["cql/walker2d-mixed/seed0"] == "todo"
    # Started again: the done runs are skipped, the failed one is tried again.
    launched.clear()
    cq.run_queue(runs, layout, core=1, max_runs=1, launch=fake_train, log=lambda m: None)
    assert launched == [("cql/walker2d-mixed/seed0", 1)]


def test_publish_is_all_or_nothing(layout, data_dir, monkeypatch) -> None:
    run = cq.queue(cq.select_rows(["pbrl"]))[0]
    write_fake_run(run.folder(layout), data_dir / "hopper-mixed.hdf5", {10: 1.0})
    copied = []

    def failing_copy(src, dst):
        if len(copied) == 2:
            raise OSError("disk full")
        copied.append(dst)
        return shutil.copyfile(src, dst)

    monkeypatch.setattr(cq.shutil, "copy2", failing_copy)
    with pytest.raises(OSError, match="disk full"):
        cq.publish(run, layout)
    parent = run.published(layout).parent
    assert list(parent.iterdir()) == []  # neither the run nor a temporary folder
    assert all(".tmp-" in str(p) for p in copied)  # it was filling a temporary folder
    assert cq.states([run], layout)[0].state == "finished"
    # A finished, unpublished run is published without training again.
    monkeypatch.undo()
    out = cq.run_queue([run], layout, core=1, launch=lambda *a: pytest.fail("trained"),
                       log=lambda m: None)
    assert out.published == [run.key] and out.trained == []
    assert cq.states([run], layout)[0].state == "done"


def test_launch_appends_to_the_log_pinned_to_a_core(layout, monkeypatch) -> None:
    if shutil.which("taskset") is None:
        pytest.skip("no taskset")
    run = cq.queue(cq.select_rows(["pbrl"]))[0]
    monkeypatch.setattr(cq, "train_argv", lambda r, w: [
        "python", "-c", "import os, sys; print(os.environ['XLA_FLAGS'], "
        "sorted(os.sched_getaffinity(0))); sys.exit(3)"])
    assert cq.launch_train(run, layout, 0) == 3
    assert cq.launch_train(run, layout, 0) == 3
    log = run.log(layout).read_text().splitlines()
    assert len(log) == 4 and log[0].startswith("# ") and "taskset -c 0" in log[0]
    assert log[1] == log[3] == "--xla_force_host_platform_device_count=1 [0]"


# ------------------------------------------------------------------ table and curves


def fake_results(root: Path, data: Path) -> None:
    """Two rows on one mixed set: alpha (3 seeds, budget 30) and beta (2 seeds, 20)."""
    alpha = {0: [10, 40, 30], 1: [20, 50, 34], 2: [30, 60, 32]}
    beta = {0: [5, 15], 1: [7, 11]}
    for i, s in alpha.items():
        write_fake_run(root / "alpha" / "hopper-mixed" / f"seed{i}", data,
                       dict(zip((10, 20, 30), map(float, s))))
    for i, s in beta.items():
        write_fake_run(root / "beta" / "hopper-mixed" / f"seed{i}", data,
                       dict(zip((10, 20), map(float, s))), algo="cql", members=2,
                       actor=(256, 256, 256))
    for p in root.rglob(records.CHECKPOINT_DIR):  # results never hold checkpoints
        shutil.rmtree(p)


def campaign_runs(root: Path) -> list[records.Run]:
    """The runs under a results root as the table reads them: one per ``<row>/<set>``."""
    return results.merge_seed_folders(records.load_runs([str(root)]))


@pytest.fixture()
def alpha_run(tmp_path: Path, data_dir: Path) -> records.Run:
    """``fake_results``' first row (alpha, 3 seeds) on hopper-mixed."""
    fake_results(tmp_path / "results", data_dir / "hopper-mixed.hdf5")
    return campaign_runs(tmp_path / "results")[0]


def test_campaign_table_shows_data_parts_final_best_and_budgets(tmp_path, data_dir) -> None:
    root = tmp_path / "results"
    fake_results(root, data_dir / "hopper-mixed.hdf5")
    runs = campaign_runs(root)
    assert [(r.row, r.set_name, r.seeds.tolist()) for r in runs] == [
        ("alpha", "hopper-mixed", [0, 1, 2]), ("beta", "hopper-mixed", [0, 1])]
    md = results.results_markdown(runs, env_table=False)
    assert ("### hopper-mixed: `hopper-mixed.hdf5`, `--env=hopper-medium-replay`, "
            "evaluated in Hopper-v5") in md
    assert ("**23.0** over 5 episodes; its parts, in storage order: policy `pol` (50 % of "
            "transitions, 2 episodes) **50.0**; noisy `pol@0.5` (25 % of transitions, 1 "
            "episodes) **10.0**; random `random` (25 % of transitions, 2 episodes) **2.5**.") in md
    # score: the mean over seeds of each seed's mean over the evaluations in the last 50k
    # steps (all three here: 26.7, 34.7, 40.7); final: mean ± std (ddof 0) of 30, 34, 32;
    # best: the step-20 mean of 40, 50, 60. The fake runs record no Q.
    assert ("| alpha | mimoq | **34.0 ± 5.7** | 32.0 ± 1.6 | 3/3 | 50.0 | 20 | "
            "— (no critic) | 30 | 2×256 | 10 | 0.0 |") in md
    assert ("| beta | cql | **9.5 ± 0.5** | 13.0 ± 2.0 | 2/2 | 13.0 | 20 | — (no critic) | "
            "20 (reduced) | critic 2×256, actor 3×256 | 2 | 0.0 |") in md
    assert "| *data (best part)* | *50.0* |" in md and "| alpha | 34.0 ± 5.7 (n=3) |" in md
    assert "## Table 2" not in md and "nan" not in md.lower()
    # Where the data file is not: the stored level, else "not available".
    (data_dir / "hopper-mixed.hdf5").unlink()
    assert "**23.0** over 5 episodes" not in results.results_markdown(runs, False)
    assert "not available" in results.results_markdown(runs, False)
    tiny_mixed_file(tmp_path / "elsewhere" / "hopper-mixed.hdf5")
    level = levels.data_level(tmp_path / "elsewhere" / "hopper-mixed.hdf5", REF, "feed")
    levels.save_data_level(root, level)
    assert "**23.0** over 5 episodes" in results.results_markdown(runs, False)


def test_verdict_judges_the_recommended_row_once_every_seed_is_in(tmp_path, data_dir) -> None:
    root, data = tmp_path / "results", data_dir / "hopper-mixed.hdf5"
    steps = (60_000, 80_000, 100_000)
    # per row: (seeds' constant scores, the critic's Q); td3_bc is one seed short.
    rows = {cq.VERDICT_ROW: ([60.0, 70.0, 80.0], 5.0), "bc": ([10.0, 20.0, 30.0], None),
            "td3_bc": ([40.0, 50.0], 5.0), "mimoq_k1": ([75.0, 75.0, 75.0], 5.0)}
    for row, (scores, q) in rows.items():
        for i, score in enumerate(scores):
            write_fake_run(root / row / "hopper-mixed" / f"seed{i}", data,
                           dict.fromkeys(steps, score), q=q)
    runs = campaign_runs(root)
    md = results.results_markdown(runs, env_table=False)
    assert ("| set | seeds | critic health | > bc | >= td3_bc | > mimoq_k1 | "
            ">= data (best part) |") in md
    assert ("| hopper-mixed | 3 of 3 | ok | 70.0 vs 20.0 (+50.0): met | 70.0 vs 45.0 (+25.0): "
            "pending (bar: 2 of 3 seeds) | 70.0 vs 75.0 (-5.0): not met | 70.0 vs 50.0 (+20.0): "
            "met |") in md
    # a seed of the recommended row missing: every comparison waits; a bad critic is named.
    shutil.rmtree(root / cq.VERDICT_ROW / "hopper-mixed" / "seed2")
    shutil.rmtree(root / cq.VERDICT_ROW / "hopper-mixed" / "seed1")
    write_fake_run(root / cq.VERDICT_ROW / "hopper-mixed" / "seed1", data,
                   dict.fromkeys(steps, 70.0), q=-3.0)
    md = results.results_markdown(campaign_runs(root), env_table=False)
    assert ("| hopper-mixed | 2 of 3 | s1: Q -3 <= 0 | 65.0 vs 20.0 (+45.0): pending |") in md
    assert "(+15.0): pending |" in md  # against the data's best part (50.0)
    assert results.verdict_cell((math.nan, 0, 3), (20.0, 3, 3), ">") == (
        "no score (every seed of one side diverged)")
    shutil.rmtree(root / cq.VERDICT_ROW)
    md = results.results_markdown(campaign_runs(root), env_table=False)
    assert "against its bars" not in md


def test_head_to_head_names_wins_ties_and_losses_beyond_two_standard_errors(
        tmp_path, data_dir) -> None:
    root, data = tmp_path / "results", data_dir / "hopper-mixed.hdf5"
    steps = (60_000, 80_000, 100_000)
    rows = {cq.VERDICT_ROW: [60.0, 70.0, 80.0], "bc": [10.0, 20.0, 30.0],
            "td3_bc": [40.0, 50.0], "mimoq_k1": [75.0, 75.0, 75.0], "iql": [90.0, 90.0, 90.0]}
    for row, scores in rows.items():
        for i, score in enumerate(scores):
            write_fake_run(root / row / "hopper-mixed" / f"seed{i}", data,
                           dict.fromkeys(steps, score), q=5.0)
    md = results.results_markdown(campaign_runs(root), env_table=False)
    # the gap's standard error: sqrt(10^2/3 + 10^2/3) = 8.16 against bc; sqrt(10^2/3) = 5.77
    # against a row whose seeds agree
    assert "| row | hopper-mixed |" in md
    assert "| bc | +50.0 ± 16.3: wins |" in md
    assert "| iql | -20.0 ± 11.5: loses |" in md
    assert "| mimoq_k1 | -5.0 ± 11.5: ties |" in md
    assert "| td3_bc | +25.0: pending (its 2 of 3 seeds) |" in md
    # a gap beyond two standard errors but under one point is a tie
    assert results.head_to_head_cell(np.array([16.1, 16.1]), np.array([15.9, 15.9]),
                                     2, 2) == "+0.2 ± 0.0: ties"
    assert results.head_to_head_cell(np.array([70.0, np.nan]), np.array([20.0] * 3),
                                     3, 3) == "+50.0: pending (1 of 3 seeds)"
    assert results.head_to_head_cell(np.array([np.nan]), np.array([20.0]), 1, 1) == (
        "no score (every seed of one side diverged)")
    shutil.rmtree(root / cq.VERDICT_ROW)
    assert "against every row" not in results.results_markdown(campaign_runs(root), False)


def _health(run, q: list[float], loss: list[float] | None = None,
            alpha: list[float] | None = None, q_max: float | None = 500.0,
            steps: range = range(0, 100_001, 5_000)) -> list[str]:
    """``critic_health`` of one seed whose records at ``steps`` (0, 5k, ..., 100k) hold
    ``q``."""
    loss = loss or [10.0] * len(steps)
    alpha = alpha or [0.1] * len(steps)
    train = [{"step": st, "seed_index": 0, "train/q_mean": v, "train/critic_loss": lo,
              "train/alpha": a} for st, v, lo, a in zip(steps, q, loss, alpha)]
    return results.critic_health(dataclasses.replace(run, train=train), 0, q_max)


def test_critic_health_names_each_criterion_a_seed_fails(alpha_run) -> None:
    run = alpha_run
    flat = [50.0] * 21
    assert _health(run, flat) == []
    assert _health(run, flat[:-1] + [-3.0]) == ["Q -3 <= 0"]
    assert _health(run, flat, q_max=40.0) == ["Q 50 > 40"]
    # the bounds hold at every record of the window, not at its end alone
    over = flat[:13] + [58.0, 59.0] + flat[15:]
    assert _health(run, over, q_max=55.0) == ["Q 59 > 55 at 70k (2 of 10 records)"]
    assert _health(run, over[:10] + [70.0] + over[11:], q_max=55.0) == [
        "Q 59 > 55 at 70k (2 of 10 records)"]  # before the window: not counted
    assert _health(run, flat[:12] + [-1.0] + flat[13:])[0] == "Q -1 <= 0 at 60k"
    assert _health(run, flat[:-1] + [80.0]) == ["Q x1.6 over the last 50k"]
    # a fall to 30 at 75k and back: the end-to-start ratio alone would pass it
    assert _health(run, flat[:15] + [30.0] + flat[16:]) == ["Q x0.6 at 75k"]
    assert _health(run, flat[:15] + [30.0] + flat[16:-1] + [80.0]) == [
        "Q x1.6 over the last 50k"]
    # a fall at the last record only: the end-to-start ratio has no lower bound
    assert _health(run, flat[:-1] + [30.0]) == ["Q x0.6 at 100k"]
    assert _health(run, flat[:-1] + [40.0]) == []
    assert _health(run, flat[:5] + [10.0] + flat[6:]) == []  # before the window
    # the critic loss: its mean over the window's last tenth against its first tenth's
    assert _health(run, flat, loss=[10.0] * 20 + [20.0]) == ["critic loss x2"]
    assert _health(run, flat, loss=[10.0] * 20 + [14.0]) == []
    assert _health(run, flat, alpha=[0.1] * 20 + [0.01]) == ["Δln α -2.3"]
    assert _health(run, flat, alpha=[0.1] * 20 + [0.2]) == []
    # A reduced budget (50k): its second half is the window, not its first records, where
    # Q rises as any critic learns (10 at the start to 50 by 25k).
    rise = [10.0, 20.0, 30.0, 40.0, 45.0] + [50.0] * 6
    assert _health(run, rise, steps=range(0, 50_001, 5_000)) == []
    assert _health(run, rise[:-1] + [30.0], steps=range(0, 50_001, 5_000)) == [
        "Q x0.6 at 50k"]
    train = [{"step": st, "seed_index": seed, "train/q_mean": 50.0}
             for st in range(500, 20_001, 500) for seed in run.seeds]
    assert results.health_text(dataclasses.replace(run, train=train), {}) == "ok (last 10k)"
    falls = [{**r, "train/q_mean": 20.0} if r["step"] == 20_000 and r["seed_index"] == 1
             else r for r in train]
    assert results.health_text(dataclasses.replace(run, train=falls), {}) == (
        "s1: Q x0.4 at 20k (last 10k)")
    rises = [{**r, "train/q_mean": 90.0} if r["step"] == 20_000 and r["seed_index"] == 1
             else r for r in train]
    assert results.health_text(dataclasses.replace(run, train=rises), {}) == (
        "s1: Q x1.8 over the last 10k")  # the window named once
    assert results.health_text(dataclasses.replace(
        run, train=[{**r, "step": r["step"] * 5} for r in train]), {}) == "ok"


def test_wall_hours_add_up_each_seeds_stretches_across_resumes(alpha_run) -> None:
    run = alpha_run
    # seed 0: 1,800 s, then a resume that ran 900 s more; seed 1: 3,600 s in one stretch.
    train = [{"step": st, "wall_time": w, "seed_index": seed} for seed, st, w in (
        (0, 10, 600.0), (1, 10, 1200.0), (0, 20, 1800.0), (0, 30, 300.0), (1, 30, 3600.0),
        (0, 40, 900.0), (1, 40, None))]
    assert results.wall_hours(dataclasses.replace(run, train=train)) == pytest.approx(
        (1800 + 900 + 3600) / 3600)
    md = results.results_markdown([dataclasses.replace(run, train=train)], env_table=False)
    assert "| 30 | 2×256 | 10 | 1.8 |" in md and "3 seed-runs, 1.8 h of process wall" in md


def test_campaign_curves_and_corrupt_line_warning(tmp_path, data_dir) -> None:
    root, out = tmp_path / "results", tmp_path / "docs" / "campaign"
    fake_results(root, data_dir / "hopper-mixed.hdf5")
    runs = campaign_runs(root)
    assert plot.panel_title(runs[0]) == "hopper-mixed.hdf5 (--env=hopper-medium-replay)"
    assert plot.data_references(runs) == {"set:hopper-mixed": ("data: policy part (pol)", 50.0)}
    bad = root / "beta" / "hopper-mixed" / "seed1" / records.EVAL_FILE
    with open(bad, "a") as f:
        f.write('{"step": 30, "normalized_sc')  # cut short by a kill
    proc = subprocess.run([sys.executable, "-m", "experiments.plot", str(root),
                           f"--out={out}"], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert f"warning: {bad}:3: skipped a corrupt record" in proc.stderr
    for png in ("learning_curves.png", "training_curves.png", "scores.png"):
        assert (out / png).stat().st_size > 10_000
    md = (out / "results.md").read_text()
    assert "| beta | cql | **9.5 ± 0.5** | 13.0 ± 2.0 | 2/2 |" in md


def test_score_figure_draws_the_tables_per_seed_scores_best_first(tmp_path, data_dir) -> None:
    root = tmp_path / "results"
    fake_results(root, data_dir / "hopper-mixed.hdf5")
    write_fake_run(root / "gamma" / "hopper-mixed" / "seed0", data_dir / "hopper-mixed.hdf5",
                   {10: 60.0, 20: 70.0, 30: 80.0})
    runs = campaign_runs(root)
    lines = plot.score_lines(runs, plot.short_labels(runs))
    # gamma 70.0 > alpha 34.0 (seeds 26.7, 34.7, 40.7) > beta 9.5, which stopped at 20.
    assert [(tick, name) for tick, name, _ in lines] == [
        ("gamma n=1", "gamma"), ("alpha n=3", "alpha"), ("beta (20 steps) n=2", "beta")]
    np.testing.assert_allclose(lines[1][2], [80 / 3, 104 / 3, 122 / 3])
    assert np.mean(lines[1][2]) == pytest.approx(34.0) and np.mean(lines[2][2]) == 9.5
    assert plot.plot_campaign_scores(runs, tmp_path / "scores.png")
    assert not plot.plot_campaign_scores([dataclasses.replace(r, set_name=None) for r in runs],
                                         tmp_path / "none.png")
    assert not (tmp_path / "none.png").exists()


def test_campaign_training_curves_one_line_of_panels_per_set(tmp_path, data_dir,
                                                             monkeypatch) -> None:
    """Each set its own line of panels, every row in the learning curves' colour; one
    runaway critic puts its panel on a symmetric-log axis and leaves the others linear."""
    root = tmp_path / "results"
    for set_name in ("hopper-mixed", "walker2d-mixed"):
        for row, q in (("alpha", 50.0), ("beta", 60.0)):
            write_fake_run(root / row / set_name / "seed0", data_dir / f"{set_name}.hdf5",
                           {10: 1.0, 20: 2.0}, q=q)
    write_fake_run(root / "gamma" / "walker2d-mixed" / "seed0", data_dir / "walker2d-mixed.hdf5",
                   {10: 1.0, 20: 2.0}, q=4e6)
    runs = campaign_runs(root)
    short = plot.short_labels(runs)
    colours = plot.curve_colours(runs, short)
    drawn, scales = [], []
    monkeypatch.setattr(plot, "_band", lambda ax, x, v, colour, label: drawn.append(
        (id(ax), label.split(" ")[0], colour)))
    real_scale = plot.wide_scale
    monkeypatch.setattr(plot, "wide_scale", lambda ax, values: (
        real_scale(ax, values), scales.append(ax.get_yscale())))
    assert plot.plot_training_curves(runs, tmp_path / "training.png")
    assert all(colour == colours[name] for _, name, colour in drawn)
    # Two sets x 4 panels; the records hold critic loss and Q only, so two panels per set
    # draw: alpha and beta on hopper-mixed, gamma too on walker2d-mixed.
    per_panel = {}
    for panel, name, _ in drawn:
        per_panel.setdefault(panel, []).append(name)
    assert len(scales) == 2 * len(plot.TRAINING_PANELS)
    assert sorted(per_panel.values()) == [["alpha", "beta"]] * 2 + [["alpha", "beta", "gamma"]] * 2
    # Q: linear on hopper-mixed (50, 60), symlog on walker2d-mixed (4e6 beside them).
    assert scales[1] == "linear" and scales[len(plot.TRAINING_PANELS) + 1] == "symlog"


def test_vmapped_and_table2_layouts_hold_all_seeds_in_one_unpinned_process() -> None:
    gpu = cq.Layout(Path("runs/g"), Path("results/g"), vmapped=True, seeds=4, steps=1_000_000)
    runs = cq.queue(cq.select_rows(["mimoq", "cql"], gpu), gpu)
    assert len(runs) == 6 + 2 and {r.seed for r in runs} == {None}
    mimoq = next(r for r in runs if r.row.name == "mimoq")
    argv = cq.train_argv(mimoq, gpu)
    assert "--seeds=4" in argv and "--steps=1000000" in argv
    assert argv[-1] == "--out=runs/g/mimoq/hopper-mixed/seeds4"
    assert "taskset" not in cq.shell_line(runs[0], gpu, core=1)
    assert "XLA_FLAGS" not in cq.shell_line(runs[0], gpu, core=1)
    # One runner on the CPU: unpinned by default, as a train started by hand.
    assert not cq.shell_line(runs[0], cq.Layout(), cq.UNPINNED).startswith(("XLA", "taskset"))
    table2 = cq.Layout(Path("runs/t"), Path("results/t"), vmapped=True, table2=True)
    runs = cq.queue(cq.select_rows(None, table2), table2)
    assert len(runs) == 15 and all(r.row.steps == 3_000_000 and r.row.seeds == 4 for r in runs)
    argv = cq.train_argv(runs[0], table2)
    assert "--preset=paper" in argv and not any(a.startswith("--dataset") for a in argv)
    assert not any(a.startswith("--hidden") for a in argv)  # the paper's 3 x 256 defaults
    cq.check_data(runs, table2)  # D4RL files are found by train, not by the queue
    with pytest.raises(Exception, match="unknown row"):
        cq.select_rows(["bc"], table2)


def test_core_check_takes_unpinned_and_refuses_a_core_it_may_not_use() -> None:
    from experiments import campaign
    from mimoq_jax.errors import UserError
    campaign.check_core(cq.UNPINNED)  # the flag's default: every free core
    campaign.check_core(min(os.sched_getaffinity(0)))
    with pytest.raises(UserError, match="--core=4096: not a core"):
        campaign.check_core(4096)
