"""The training loop, in process, with a tiny agent: intervals, records, stop + resume,
divergence, run-folder identity; and the loop's pure helpers."""

from __future__ import annotations

import dataclasses
import json
import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mimoq_jax import chunks, records, seeds
from mimoq_jax.algorithms import make_agent
from mimoq_jax.config import Config
from mimoq_jax.data import open_dataset
from mimoq_jax.errors import UserError
from mimoq_jax.run import RunFolder, identity_differences
from mimoq_jax.training import START_DIAGNOSTICS, LoopOptions, episode_start_rows, train
from tests.conftest import Collect

TINY = Config(num_members=2, hidden_dims=(16, 16), actor_hidden_dims=(16, 16), batch_size=32)
OPTS = LoopOptions(seeds=2, steps=300, eval_every=100, eval_episodes=1, max_episode_steps=20,
                   chunk_steps=64, status_seconds=0.0)


@pytest.fixture(scope="module")
def dataset(hopper_file):
    return open_dataset("hopper-random", path=hopper_file)


def agent(cfg: Config = TINY):
    return make_agent(cfg, 11, 3)


def leaves(folder: RunFolder, step: int) -> list[np.ndarray]:
    with np.load(folder.checkpoints.path(step)) as f:
        return [f[k] for k in sorted(f.files) if k.startswith("leaf_")]


@pytest.fixture(scope="module")
def reference(dataset, tmp_path_factory):
    folder = RunFolder(tmp_path_factory.mktemp("reference") / "run")
    summary = train(agent(), dataset, [{}], OPTS, folder)
    return folder, summary


def test_evaluations_land_on_every_interval_and_the_last_step(dataset, tmp_path):
    # Intervals that share no multiple with each other nor with the chunk size.
    opts = dataclasses.replace(OPTS, seeds=1, steps=700, eval_every=300, checkpoint_every=250)
    folder = RunFolder(tmp_path / "run")
    train(agent(), dataset, [{}], opts, folder)
    evals = records.read_jsonl(folder.eval_path)
    assert [r["step"] for r in evals] == [300, 600, 700]
    assert folder.checkpoints.steps() == [700, 500]  # 250, 500, 700; newest two kept


def test_records_hold_every_metric_and_diagnostic(reference):
    folder, summary = reference
    evals = records.read_jsonl(folder.eval_path)
    assert [(r["step"], r["seed_index"]) for r in evals] == [
        (s, i) for s in (100, 200, 300) for i in (0, 1)]
    trains = records.read_jsonl(folder.train_path)
    assert trains and {r["step"] for r in trains} >= {100, 200, 300}
    rec = trains[-1]
    for key in records.TRAIN_KEYS:
        assert key in rec
    diag = agent().diagnostics  # every key diagnostics returns is recorded
    state = agent().init(jax.random.PRNGKey(0))
    batch = {k: jnp.zeros((4, 11 if "obs" in k else 3)) for k in
             ("observations", "actions", "next_observations")}
    batch["rewards"] = jnp.ones((4,))
    for key, value in jax.eval_shape(diag, state, batch, jax.random.PRNGKey(1)).items():
        got = rec[f"diag/{key}"]
        assert (np.shape(got) == value.shape), key  # vectors stored as lists
    for key in ("critic_loss", "alpha", "entropy", "q_mean", "q_abs_max"):
        assert np.isfinite(rec[f"train/{key}"])
    # the same diagnostics again on episode-start states: other states, other values
    for key in START_DIAGNOSTICS:
        assert np.isfinite(rec[f"diag/start_{key}"])
        assert rec[f"diag/start_{key}"] != rec[f"diag/{key}"], key
    # different seeds learn different agents
    last = [r for r in evals if r["step"] == 300]
    assert last[0]["train/critic_loss"] != last[1]["train/critic_loss"]
    assert summary["step"] == 300 and len(summary["runs"][0]["scores"]) == 2
    config = folder.config()
    assert config["identity"]["data"]["sha256"] and config["versions"]["jax"] == jax.__version__
    assert config["source"] == "file"


def test_episode_start_rows_follow_every_terminal_and_timeout() -> None:
    data = {"terminals": np.array([0, 0, 1, 0, 0, 0, 1], bool),
            "timeouts": np.array([0, 0, 0, 0, 1, 0, 0], bool)}
    assert episode_start_rows(data).tolist() == [0, 3, 5]
    assert episode_start_rows({"rewards": np.zeros(3)}).size == 0
    assert episode_start_rows({"terminals": np.zeros(0), "timeouts": np.zeros(0)}).size == 0


def test_stop_checkpoints_at_once_and_the_resumed_run_equals_an_uninterrupted_one(
        dataset, reference, tmp_path):
    ref_folder, _ = reference
    folder = RunFolder(tmp_path / "stopped")
    stop = chunks.StopRequest()
    reporter = Collect(on_status=lambda s: stop.set("SIGTERM") if s.step >= 128 else None)
    # "At once": the checkpoint is of the step the stop was answered at, before the end.
    with pytest.raises(chunks.Interrupted) as stopped:
        train(agent(), dataset, [{}], OPTS, folder, reporter, stop)
    assert folder.checkpoints.steps() == [stopped.value.step] and stopped.value.step < 300
    train(agent(), dataset, [{}], OPTS, folder, Collect())  # the same call resumes
    # every record alike, train/* included (step windows), but for the time fields
    comparable = lambda path: [{k: v for k, v in r.items()
                                if k not in ("wall_time", "updates_per_s")}
                               for r in records.read_jsonl(path)]
    for name in (records.EVAL_FILE, records.TRAIN_FILE):
        assert comparable(folder.path / name) == comparable(ref_folder.path / name), name
    for a, b in zip(leaves(folder, 300), leaves(ref_folder, 300)):
        np.testing.assert_array_equal(a, b)


def test_a_stop_during_a_long_chunk_is_answered_before_it_ends(dataset, tmp_path,
                                                               monkeypatch):
    # The first chunk (compiling, then 16k steps) cannot end before the stop is polled
    # for (every 50 ms); the order of events is checked, not how long they took.
    opts = dataclasses.replace(OPTS, seeds=1, steps=32_768, chunk_steps=16_384,
                               eval_episodes=0)
    folder, stop = RunFolder(tmp_path / "run"), chunks.StopRequest()
    chunk_ended = threading.Event()
    in_background = chunks.run_in_background

    def stop_during_the_chunk(fn, stop_request, **kw):
        def chunk():
            try:
                return fn()
            finally:
                chunk_ended.set()
        stop.set("SIGINT")  # seen first by the poll, once the chunk runs
        return in_background(chunk, stop_request, **kw)

    monkeypatch.setattr(chunks, "run_in_background", stop_during_the_chunk)
    with pytest.raises(chunks.Interrupted) as stopped:
        train(agent(), dataset, [{}], opts, folder, Collect(), stop)
    answered_before_the_end = not chunk_ended.is_set()
    assert stopped.value.checkpoint_step is None  # the message must not claim one
    chunks.wait_for_background()
    assert answered_before_the_end and chunk_ended.is_set()  # left to finish on its own
    assert folder.checkpoints.steps() == []  # no step completed: nothing new to keep


def test_one_row_diverges_the_others_go_on(dataset, tmp_path):
    opts = dataclasses.replace(OPTS, seeds=1, steps=192, eval_every=96, q_divergence=1000.0)
    bad, good = RunFolder(tmp_path / "bad"), RunFolder(tmp_path / "good")
    summary = train(agent(), dataset, [{"critic_lr": 3e-4}, {"critic_lr": 50.0}], opts, bad)
    train(agent(), dataset, [{"critic_lr": 3e-4}, {"critic_lr": 1e-3}], opts, good)
    evals = records.read_jsonl(bad.eval_path)
    broken = [r for r in evals if r["row"] == 1]
    assert broken[-1]["diverged"] and broken[-1]["diverged_step"] > 0
    assert all(r["normalized_score"] is None for r in broken if r["diverged"])  # NaN
    healthy = [r for r in evals if r["row"] == 0]
    assert not any(r["diverged"] for r in healthy)
    assert healthy == [r for r in records.read_jsonl(good.eval_path) if r["row"] == 0]
    assert summary["runs"][1]["diverged_seeds"] == [0]


def test_corrupt_newest_checkpoint_falls_back(dataset, tmp_path):
    opts = dataclasses.replace(OPTS, seeds=1, steps=200, checkpoint_every=100)
    folder = RunFolder(tmp_path / "run")
    train(agent(), dataset, [{}], opts, folder)
    newest = folder.checkpoints.path(200)
    newest.write_bytes(newest.read_bytes()[:1000])  # cut short
    reporter = Collect()
    train(agent(), dataset, [{}], dataclasses.replace(opts, steps=300), folder, reporter)
    assert any("skipping corrupt checkpoint" in m for m in reporter.messages)
    assert any("from step 100" in m for m in reporter.messages)
    assert folder.checkpoints.steps() == [300, 200]


def test_no_resume_starts_over_and_leaves_no_old_checkpoint(dataset, tmp_path):
    opts = dataclasses.replace(OPTS, seeds=1, steps=192, eval_every=96, checkpoint_every=64)
    folder = RunFolder(tmp_path / "run")
    train(agent(), dataset, [{}], opts, folder)
    train(agent(), dataset, [{}], dataclasses.replace(opts, steps=96, resume=False), folder)
    assert folder.checkpoints.steps() == [96, 64]
    assert [r["step"] for r in records.read_jsonl(folder.eval_path)] == [96]


def test_a_folder_of_another_run_is_refused_naming_what_differs(dataset, reference,
                                                                tmp_path):
    folder, _ = reference
    other = dataclasses.replace(dataset, identity={**dataset.identity, "sha256": "0" * 16})
    with pytest.raises(UserError, match=r"holds another run \(data.sha256"):
        train(agent(), other, [{}], OPTS, folder)
    with pytest.raises(UserError, match="num_members: 2 -> 3"):
        train(agent(dataclasses.replace(TINY, num_members=3)), dataset, [{}], OPTS, folder)
    (tmp_path / "stuff").mkdir()
    (tmp_path / "stuff" / "notes.txt").write_text("mine")
    with pytest.raises(UserError, match="not a run folder"):
        RunFolder(tmp_path / "stuff").check_usable()
    (tmp_path / "a_file").write_text("x")
    with pytest.raises(UserError, match="is a file"):
        RunFolder(tmp_path / "a_file").check_usable()


# ----------------------------------------------------------------- pure helpers


def test_next_chunk_length_cuts_at_every_boundary():
    assert chunks.next_chunk_length(0, 2000, 256, (1000, 0)) == 256
    assert chunks.next_chunk_length(768, 2000, 256, (1000, 0)) == 232
    assert chunks.next_chunk_length(1000, 1100, 256, (1000, 0)) == 100
    assert chunks.next_chunk_length(0, 10_000, 4096, (300, 250)) == 250
    assert chunks.next_chunk_length(250, 10_000, 4096, (300, 250)) == 50


def test_choose_chunk_size_fits_the_target():
    assert chunks.choose_chunk_size(0.01, 2.0) == 128
    assert chunks.choose_chunk_size(1e-4, 2.0) == 16384
    assert chunks.choose_chunk_size(10.0, 2.0) == chunks.CHUNK_SIZES[0]


def test_a_chunk_runs_its_first_n_active_steps_only():
    """``n_active`` of a larger executable's steps are those steps of a chunk of exactly
    that size, bit for bit; the steps past it leave the state alone and report zeros."""
    from tests.random_data import random_action_dataset
    from mimoq_jax.data.replay import to_device
    a = agent()
    data = to_device(random_action_dataset("Hopper-v5", 200, seed=0))
    state = a.init(jax.random.PRNGKey(0))
    want_state, want = seeds.one_seed_chunk(a, 5)(state, data, np.int32(5))
    got_state, per_step = seeds.one_seed_chunk(a, 8)(state, data, np.int32(5))
    jax.tree.map(np.testing.assert_array_equal, got_state, want_state)
    assert per_step.keys() == want.keys() and "nonfinite" in want
    for k in want:
        np.testing.assert_array_equal(per_step[k][:5], want[k], err_msg=k)
        np.testing.assert_array_equal(per_step[k][5:], 0.0, err_msg=k)


def test_divergence_marks_rows_once():
    div = records.Divergence.none(3)
    train_ = {"nonfinite": np.array([0, 0, 1]), "critic_loss": np.array([1.0, np.nan, 1.0]),
              "q_abs_max": np.array([5.0, 1.0, 1.0])}
    div, newly = records.update_divergence(div, train_, threshold=10.0, step=100)
    assert newly.tolist() == [False, True, True] and div.step.tolist() == [-1, 100, 100]
    train_["q_abs_max"] = np.array([50.0, 1.0, 1.0])
    div, newly = records.update_divergence(div, train_, threshold=10.0, step=200)
    assert newly.tolist() == [True, False, False] and div.step.tolist() == [200, 100, 100]


def test_identity_differences_name_the_keys():
    old = {"config": {"K": 2, "gamma": 0.99}, "data": {"sha256": "a"}}
    new = {"config": {"K": 2, "gamma": 0.9}, "data": {"sha256": "b", "rows": 3}}
    assert identity_differences(old, new) == [
        "config.gamma: 0.99 -> 0.9", "data.rows: (absent) -> 3", "data.sha256: a -> b"]


def test_a_setting_added_since_a_run_began_resumes_at_its_default_only():
    """A run folder written before a setting existed resumes while the setting keeps its
    default (the earlier behaviour), and is refused when it would change."""
    new = json.loads(json.dumps({"config": dataclasses.asdict(Config())}))
    old = {"config": {k: v for k, v in new["config"].items()
                      if k not in ("alpha_max", "critic_layer_norm")}}
    assert identity_differences(old, new) == []
    changed = json.loads(json.dumps(new))
    changed["config"]["critic_layer_norm"] = not Config().critic_layer_norm
    assert identity_differences(old, changed) == [
        f"config.critic_layer_norm: (absent) -> {changed['config']['critic_layer_norm']}"]


def test_records_round_trip_a_cut_line(tmp_path):
    path = tmp_path / "m.jsonl"
    path.write_text(json.dumps({"step": 1, "x": [1.0, 2.0]}) + "\n" + '{"step": 2, "x')
    with pytest.warns(records.SkippedRecord, match=r"m\.jsonl:2: skipped a corrupt record"):
        assert records.read_jsonl(path) == [{"step": 1, "x": [1.0, 2.0]}]
    records.truncate_jsonl(path, 0)
    assert records.read_jsonl(path) == []
