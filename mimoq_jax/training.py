"""The offline training loop: train a chunk, check divergence, evaluate, record, checkpoint.

``train`` runs ``len(grid) x seeds`` agents side by side (rows ``[grid, seed]`` flattened,
see ``mimoq_jax.records``) from a run folder's newest checkpoint to ``opts.steps``.
Chunks are sized by measured time (``mimoq_jax.chunks``) and cut at every multiple of
``eval_every`` / ``record_every`` / ``checkpoint_every`` and at the last step, so an
evaluation or record lands exactly there whatever the intervals.

What is written does not depend on how the steps were cut into chunks: each chunk's
per-step metrics are added to two step windows (``mimoq_jax.windows``), one per record
file, and divergence is judged at those windows' ends. The windows are saved in every
checkpoint, so a resumed run writes the records an uninterrupted one would. Only the
wall-time and rate fields (and the time-based status lines) depend on timing.

A stop request (Ctrl-C, SIGTERM) is answered within a poll interval: the last completed
state is checkpointed and ``Interrupted`` raised.

The loop prints nothing; it tells a ``Reporter`` (the program formats the lines).
"""

from __future__ import annotations

import contextlib
import dataclasses
import threading
import time
from typing import Any, Callable, Iterator

import jax
import numpy as np

from mimoq_jax import chunks, distributed, records, windows
from mimoq_jax import seeds as seeds_lib
from mimoq_jax.config import method_summary
from mimoq_jax.data import normalized_score, transition_warnings
from mimoq_jax.data.transforms import DataStats
from mimoq_jax.evaluation import Evaluator
from mimoq_jax.run import RunFolder, git_commit, package_versions
from mimoq_jax.stats import finite_mean_std, royston_coefficient


@dataclasses.dataclass(frozen=True)
class LoopOptions:
    """Settings of the loop that are not the agent's (``Config``'s).

    ``chunk_steps``: a fixed chunk size (0: chosen by time from ``chunks.CHUNK_SIZES``
    so that a chunk takes about ``chunk_seconds``). A training record per agent comes
    every ``record_every`` steps (0: ``default_record_every``) and at the last step. A
    status line comes every ``log_every`` steps, or (``log_every = 0``) after the first
    timed chunk and then every ``status_seconds``; also at the last step.
    ``checkpoint_every = 0``: only at the end and on a stop. A start-up phase (building
    the agents, compiling a chunk) that lasts over ``notice_seconds`` is announced.
    """

    seeds: int = 1
    seed: int = 0
    steps: int = 1000
    eval_every: int = 1000
    eval_episodes: int = 10
    max_episode_steps: int = 1000
    checkpoint_every: int = 0
    log_every: int = 0
    status_seconds: float = 15.0
    chunk_seconds: float = 2.0
    chunk_steps: int = 0
    resume: bool = True
    q_divergence: float | None = None
    diag_batch: int = 256
    record_every: int = 0
    notice_seconds: float = 5.0


# Diagnostics taken again on states where the data's episodes start, where every
# evaluation episode starts too: on walker2d-mixed 83 % of the episode starts are short
# random-action episodes, and a critic whose values collapse there (min-head Q ~ -20 at
# every action, against 58 ten thousand steps earlier) left the policy standing still and
# falling over while Q over the whole data held (BUILD_NOTES, "the fall on walker2d-mixed").
START_DIAGNOSTICS = ("q_pi_mean", "q_pi_spread", "q_data_mean")


def episode_start_rows(data: dict) -> np.ndarray:
    """Rows of ``data`` (D4RL layout, row order) that begin an episode: row 0 and every row
    after a terminal or timeout; empty when the data has no ``terminals`` / ``timeouts``."""
    if "terminals" not in data or "timeouts" not in data:
        return np.zeros(0, int)
    ends = (np.asarray(data["terminals"]) != 0) | (np.asarray(data["timeouts"]) != 0)
    if ends.size == 0:
        return np.zeros(0, int)
    return np.flatnonzero(np.concatenate([[True], ends[:-1]]))


def default_record_every(eval_every: int, steps: int) -> int:
    """Ten training records per evaluation interval (per run, when shorter): a fixed step
    window, so the records of one command are the same on every machine."""
    return max(1, min(eval_every, steps) // 10)


def record_interval(opts: LoopOptions) -> int:
    """The training-record window, in steps, that ``opts`` stands for."""
    return opts.record_every or default_record_every(opts.eval_every, opts.steps)


@dataclasses.dataclass(frozen=True)
class Status:
    """What one status line says (live rows' means over the last chunk).
    ``updates_per_s`` and ``eta_seconds`` are None until a chunk has been timed."""

    step: int
    steps: int
    updates_per_s: float | None
    rows: int
    # None where the agent does not compute it (BC has no critic; only SAC-based agents
    # have a temperature alpha; the spreads need a diagnostic of several Q-heads).
    critic_loss: float | None
    q_mean: float | None
    q_spread: float | None
    q_pi_spread: float | None
    alpha: float | None
    score: tuple[float, float, int]
    eta_seconds: float | None
    diverged: int
    q_out_of_bounds: int = 0  # rows whose mean Q left ``records.q_bounds``
    # What shows a runaway coming (None where the agent has no such figure): the min over
    # heads' pessimism per backup over the mean reward, the policy's std and entropy.
    pessimism_ratio: float | None = None
    policy_std: float | None = None
    entropy: float | None = None
    q_start: float | None = None  # Q at policy actions on episode-start states


class Reporter:
    """Receives the loop's events; the default ignores them."""

    def message(self, text: str) -> None:
        """A one-off line (start, compile, resume, warnings)."""

    def status(self, status: Status) -> None:
        """A status line (terminal only; ``train.jsonl`` has records by steps)."""

    def records(self, kind: str, recs: list[dict]) -> None:
        """Records just written: ``kind`` is ``"eval"`` or ``"train"`` (see ``records``)."""


def run_identity(config: Any, grid: list[dict], opts: LoopOptions, dataset: Any) -> dict:
    """What must be the same for a folder to be resumed: agent settings, sweep grid,
    seeds, the data's identity and the evaluation settings."""
    return {"config": dataclasses.asdict(config), "grid": grid, "seeds": opts.seeds,
            "seed": opts.seed, "env": dataset.spec.name, "source": dataset.source,
            "data": dict(dataset.identity),
            "evaluation": {"env": dataset.eval_env.record(), "episodes": opts.eval_episodes,
                           "max_episode_steps": opts.max_episode_steps}}


def provenance(config: Any, dataset: Any, opts: LoopOptions, flags: dict | None) -> dict:
    """Recorded beside the identity, not compared on resume."""
    return {"env": dataset.spec.name, "source": dataset.source,
            "algo": config.algo,
            "data_description": dataset.description, "steps": opts.steps,
            "ref_scores": list(dataset.ref_scores),
            "royston_coefficient": royston_coefficient(config.num_members),
            "method": method_summary(config),
            "versions": package_versions(), "git_commit": git_commit(), "flags": flags or {},
            "warnings": transition_warnings(dataset.data, config.batch_size)}


@contextlib.contextmanager
def notice_if_slow(say: Callable[[str], None], text: str, after_seconds: float
                   ) -> Iterator[None]:
    """``say(text)`` from a timer thread if the block is still running after
    ``after_seconds``: a long start-up gets a line, a quick one stays quiet."""
    timer = threading.Timer(after_seconds, say, (text,))
    timer.daemon = True
    timer.start()
    try:
        yield
    finally:
        timer.cancel()


def train(agent: Any, dataset: Any, grid: list[dict], opts: LoopOptions, folder: RunFolder,
          reporter: Reporter | None = None, stop: chunks.StopRequest | None = None,
          flags: dict | None = None,
          processes: distributed.OneProcess | None = None) -> dict:
    """Train, evaluate and record every row of the grid x seeds; returns the summary.

    ``agent``: built from a ``Config`` (``agent.config``); ``dataset``: a
    ``mimoq_jax.data.Dataset`` (data, spec, source, identity, eval env, reference scores).
    ``processes``: this process's part of a multi-process run
    (``distributed.ProcessGroup``; it trains its own block of rows); default one process.
    """
    reporter = reporter or Reporter()
    procs = processes or distributed.ONE
    cfg = agent.config
    lo, hi = procs.rows(len(grid) * opts.seeds)
    recorded = provenance(cfg, dataset, opts, flags)
    # In the agent's reward units (its transforms), as its Q is.
    stats = getattr(agent, "stats", None) or DataStats()
    rewards = stats.scale_rewards(np.asarray(dataset.data["rewards"], np.float32))
    recorded["q_bounds"] = list(records.q_bounds(
        rewards, cfg.gamma, opts.max_episode_steps,
        terminates=records.has_terminals(dataset.data)))
    procs.open(folder, run_identity(cfg, grid, opts, dataset), recorded)
    if procs.leader:
        for warning in recorded["warnings"]:
            reporter.message(f"warning: {warning}")
    try:
        with notice_if_slow(reporter.message, f"building {hi - lo} agent(s) ...",
                            opts.notice_seconds):
            keys = jax.numpy.tile(seeds_lib.seed_keys(opts.seed, opts.seeds), (len(grid), 1))
            hparams = {name: np.repeat([g[name] for g in grid], opts.seeds).astype(np.float32)
                       for name in grid[0]}
            state = seeds_lib.init_seeds(agent, keys[lo:hi],
                                         **{k: v[lo:hi] for k, v in hparams.items()})
            loop = _Loop(agent, dataset, grid, opts, folder, reporter, stop, state,
                         keys[lo:hi], procs, lo, tuple(recorded["q_bounds"]))
        return loop.run()
    finally:
        folder.close()


class _Loop:
    """The mutable bookkeeping of one ``train`` call (state, step, divergence, scores)."""

    def __init__(self, agent, dataset, grid, opts, folder, reporter, stop, state, keys,
                 procs, first_row, q_bounds=(-np.inf, np.inf)):
        self.agent, self.dataset, self.grid, self.opts = agent, dataset, grid, opts
        self.folder, self.reporter, self.keys = folder, reporter, keys
        # Another process's stop request is set here too, so one is always there.
        self.stop = stop if stop is not None else chunks.StopRequest()
        # This process's rows of the run: ``first_row ...`` (all of them in one process).
        self.procs, self.first_row, self.rows = procs, first_row, int(keys.shape[0])
        self.step, self.div = 0, records.Divergence.none(self.rows)
        # Rows whose mean Q is outside the bounds the rewards allow: warned once per
        # excursion, long before ``q_divergence`` (1e6 x the bound) stops them.
        self.q_bounds = q_bounds
        self.q_outside = np.zeros(self.rows, bool)
        self.scores = np.full(self.rows, np.nan)
        self.record_every = record_interval(opts)
        # Cut points of the chunks: every record, evaluation, checkpoint and status step.
        self.intervals = (opts.eval_every, self.record_every, opts.checkpoint_every,
                          opts.log_every)
        # Metrics since the previous evaluation / training record.
        self.windows = {"eval": windows.Window(), "train": windows.Window()}
        self.checkpointed = 0  # a fresh state needs no checkpoint
        # The records each file got last, kept in every checkpoint: a resume writes back
        # what the file lost of them (a torn last line), so no record step goes missing.
        self.last_records: dict[str, list[dict]] = {"eval": [], "train": []}
        self.reevaluate = False
        self.started, self.last_status = time.perf_counter(), None
        self._diag: tuple[int, dict] | None = None
        self._resume(state)
        # This process's devices only: in a multi-process run an agent never spans hosts.
        self.runner = seeds_lib.SeedRunner(agent, devices=jax.local_devices())
        self.state, self.data = self.runner.place(self.state, dataset.data)
        self.diagnostics = seeds_lib.vmapped_diagnostics(agent)
        self.act = seeds_lib.vmapped_act(agent)
        if self.runner.strategy == "per_seed":
            # One row per call, as its training runs: a row's diagnostics and actions then
            # do not depend on how many rows a process holds (one process or many).
            self.diagnostics = distributed.RowByRow(self.diagnostics, rows=(0, 2))
            self.act = distributed.RowByRow(self.act, rows=(0, 1))
        data = dataset.data
        self.threshold = opts.q_divergence or records.divergence_threshold(
            data["rewards"], agent.config.gamma, opts.max_episode_steps)
        rng = np.random.default_rng(opts.seed)
        n = data["rewards"].shape[0]
        picked = rng.choice(n, min(opts.diag_batch, n), replace=False)
        placed = self.runner.first_copy(self.data)
        self.diag_batch = {k: v[picked] for k, v in placed.items()}
        starts, self.start_batch = episode_start_rows(data), None
        if starts.size:
            # As many rows as the main batch (some drawn twice where the data has fewer
            # starts), so the diagnostics' compiled program serves both.
            rows = rng.choice(starts, picked.size, replace=starts.size < picked.size)
            self.start_batch = {k: v[rows] for k, v in placed.items()}

    # ------------------------------------------------------------------ the loop
    def run(self) -> dict:
        opts = self.opts
        evaluator = (Evaluator(self.dataset.eval_env, self.rows, opts.eval_episodes,
                               opts.max_episode_steps) if opts.eval_episodes > 0 else None)
        sizer = chunks.ChunkSizer(opts.chunk_steps, opts.chunk_seconds,
                                  chunks.size_cap(self.intervals), self.reporter.message,
                                  self.rows)
        self.stop.armed = True  # a signal now asks for a checkpoint, not an exit
        try:
            if self.reevaluate:
                self._evaluate(evaluator)
            while self.step < opts.steps:
                # Every process of a run stops, or goes on, at the same step alike.
                verdict = self.procs.next_chunk(self.stop, bool(self.div.diverged.all()),
                                                sizer.size)
                if verdict.all_diverged:
                    break
                if verdict.stop:
                    raise chunks.StopRequested
                sizer.size = verdict.size
                n = chunks.next_chunk_length(self.step, opts.steps, sizer.size,
                                             self.intervals)
                per_step = self._train_chunk(sizer, n)
                self.windows = {k: windows.add(w, per_step, n) for k, w in self.windows.items()}
                eval_due, record_due = self._due(opts.eval_every), self._due(self.record_every)
                if eval_due or record_due:
                    self._check_divergence()
                if eval_due:
                    self._evaluate(evaluator)
                if record_due:
                    self._record(sizer.rate)
                if self._status_due(sizer):
                    self._status(windows.means(windows.add(windows.Window(), per_step, n)),
                                 sizer)
                if self._checkpoint_due():
                    self._checkpoint()
        except chunks.StopRequested:
            self._checkpoint()
            raise chunks.Interrupted(self.step, self.stop.reason,
                                     self.checkpointed or None) from None
        finally:
            self.stop.armed = False
            if evaluator is not None:
                evaluator.close()
        run = self.procs.all_rows({"scores": self.scores, "diverged": self.div.diverged,
                                   "diverged_step": self.div.step})
        div = records.Divergence(run["diverged"], run["diverged_step"])
        if div.diverged.all():
            self.reporter.message(f"every agent diverged by step {self.step}; stopping")
            self._checkpoint()
        summary = records.final_scores_summary(self.grid, opts.seeds, run["scores"], div,
                                               self.step)
        self.procs.write_summary(self.folder, summary)
        return summary

    # ------------------------------------------------------------------ its parts
    def _due(self, interval: int) -> bool:
        """At a multiple of ``interval`` or the last step: a window ends here."""
        return self.step % interval == 0 or self.step == self.opts.steps

    def _status_due(self, sizer: "chunks.ChunkSizer") -> bool:
        opts = self.opts
        if self.step == opts.steps:
            return True
        if opts.log_every:
            return self.step % opts.log_every == 0
        return not sizer.just_compiled and (
            self.last_status is None
            or time.perf_counter() - self.last_status >= opts.status_seconds)

    def _checkpoint_due(self) -> bool:
        every = self.opts.checkpoint_every
        return (every > 0 and self.step % every == 0) or self.step == self.opts.steps

    def _resume(self, state) -> None:
        self.state = state
        if not self.opts.resume:
            self.procs.start_fresh(self.folder)
            return
        restored, extra, warnings = self.procs.restore(self.folder, state)
        for w in warnings:
            self.reporter.message(f"warning: {w}")
        if restored is not None:
            self.state, self.step = restored, int(extra["step"])
            self.div = records.Divergence(np.asarray(extra["diverged"], bool),
                                          np.asarray(extra["diverged_step"]))
            # null (a seed not scored yet, or diverged) reads back as NaN
            self.scores = np.asarray(extra["last_score"], float)
            self.checkpointed = self.step
            self.reporter.message(f"resuming {self.folder.path} from step {self.step}")
            saved = {k: windows.from_arrays(extra.get("arrays", {}), k) for k in self.windows}
            if any(w is None for w in saved.values()):
                self.reporter.message(
                    f"warning: the checkpoint holds no metric windows (an older version "
                    f"wrote it); the first records after step {self.step} average only the "
                    "steps from there")
            self.windows = {k: w or windows.Window() for k, w in saved.items()}
            self._repair_records(extra)
            if self.step > self.opts.steps:
                note = (f"--steps={self.opts.steps} is below the step this run already "
                        f"reached ({self.step}): nothing is trained, and its records and "
                        f"summary stay those of step {self.step}; a run to fewer steps "
                        "needs another --out (or --noresume)")
                self.reporter.message(f"note: {note}")
                if self.procs.leader:
                    self.folder.add_warnings([note])

    def _repair_records(self, extra: dict) -> None:
        """Write back the newest records before the checkpoint that a record file lost
        (its last line torn by a crash, or cut off): the checkpoint holds a copy. A
        checkpoint of an older version holds none; then an evaluation lost at the
        checkpoint's own step is run again (same state, same episode seeds), without its
        ``train/*`` means."""
        for kind, name in (("eval", records.EVAL_FILE), ("train", records.TRAIN_FILE)):
            saved = extra.get(f"last_{kind}")
            if saved is None:
                continue
            self.last_records[kind] = saved
            if saved and self.folder.write_back(name, saved):
                self.reporter.message(
                    f"warning: {self.folder.path / name}: the records of step "
                    f"{saved[0]['step']} were cut short or missing; written back from the "
                    "checkpoint")
        if "last_eval" not in extra and self.opts.eval_episodes > 0 and (
                self._due(self.opts.eval_every)):
            rows = set(range(self.first_row, self.first_row + self.rows))
            if not rows <= self.folder.rows_recorded(records.EVAL_FILE, self.step):
                # What is left of that evaluation goes; all of it is written again.
                records.truncate_jsonl(self.folder.eval_path, self.step - 1)
                self.reevaluate = True
                self.reporter.message(
                    f"warning: {self.folder.eval_path}: the evaluation of step {self.step} "
                    "is missing; evaluating the checkpoint again")

    def _train_chunk(self, sizer: "chunks.ChunkSizer", n: int) -> dict:
        size, state = sizer.size, self.state
        t0 = time.perf_counter()
        notice = (f"compiling a {size}-step chunk for {self.rows} agent(s) ..."
                  if size not in sizer.compiled else None)
        with (notice_if_slow(self.reporter.message, notice, self.opts.notice_seconds)
              if notice else contextlib.nullcontext()):
            # Where other processes must stop at the same step, a chunk runs to its end.
            new_state, per_step = chunks.run_in_background(
                lambda: self.runner.chunk(state, self.data, n, size),
                self.stop if self.procs.abandons_chunks else None)
        self.state, self.step = new_state, self.step + n
        sizer.measured(size, n, time.perf_counter() - t0, self.opts.steps - self.step)
        return per_step

    def _check_divergence(self) -> None:
        """Judge divergence over the longer of the two windows (both end here; it holds
        every step since the last judgement), so the step a row is marked at is a window
        end, the same for any chunking."""
        window = max(self.windows.values(), key=lambda w: w.steps)
        window_means = windows.means(window)
        self.div, newly = records.update_divergence(self.div, window_means, self.threshold,
                                                    self.step)
        for row in np.flatnonzero(newly):
            run_row = self.first_row + row
            self.reporter.message(
                f"warning: row {run_row} "
                f"({records.run_name(self.grid[run_row // self.opts.seeds])}, "
                f"seed {run_row % self.opts.seeds}) diverged by step {self.step}"
                + (f" (|Q| max {window_means['q_abs_max'][row]:.3g})"
                   if "q_abs_max" in window_means else ""))

    def _diagnostics(self) -> dict:
        """The diagnostics of the current state (computed once per step), and
        ``START_DIAGNOSTICS`` again on episode-start states as ``start_<name>``."""
        if self._diag is None or self._diag[0] != self.step:
            diag = jax.device_get(self.diagnostics(self.state, self.diag_batch,
                                                          self.keys))
            if self.start_batch is not None:
                at_start = jax.device_get(self.diagnostics(self.state, self.start_batch,
                                                           self.keys))
                diag = {**diag, **{f"start_{k}": at_start[k] for k in START_DIAGNOSTICS
                                   if k in at_start}}
            self._diag = (self.step, {k: np.asarray(v) for k, v in diag.items()})
        return self._diag[1]

    def _take_window(self, name: str) -> dict:
        """The means of the window that ends here; a new one starts."""
        means = windows.means(self.windows[name])
        self.windows[name] = windows.Window()
        return means

    def _evaluate(self, evaluator) -> None:
        opts = self.opts
        window_means = self._take_window("eval")
        if evaluator is None:
            return
        live = ~self.div.diverged
        act = self.act
        result = evaluator.run(lambda obs: np.asarray(act(self.state.actor_params, obs)),
                               seed=records.eval_seed(opts.seed, self.step), active=live,
                               first_seed=self.first_row)
        finite = np.isfinite(result.returns)
        per_row = np.where(finite.any(axis=1), np.where(finite, result.returns, 0.0).sum(1)
                           / np.maximum(finite.sum(1), 1), np.nan)
        self.scores = np.where(self.div.diverged, np.nan,
                               normalized_score(self.dataset.spec, per_row))
        recs = records.eval_records(
            self.step, self.grid, opts.seeds, result.returns, self.scores, self.div.diverged,
            self.div.step, window_means, self._diagnostics(), first_row=self.first_row)
        self.folder.append(self.folder.eval_path, recs)
        self.last_records["eval"] = recs
        self.reporter.records("eval", recs)

    def _record(self, rate: float | None) -> None:
        """A training record per row: the window's means and the diagnostics now."""
        window_means = self._take_window("train")
        wall = time.perf_counter() - self.started
        recs = records.train_records(self.step, wall, rate, self.grid, self.opts.seeds,
                                     self.div.diverged, window_means, self._diagnostics(),
                                     first_row=self.first_row)
        if "q_mean" in window_means:
            self._check_q_bounds(np.asarray(window_means["q_mean"], float), recs)
        self.folder.append(self.folder.train_path, recs)
        # Kept without the time fields, so that a checkpoint, like the records, does not
        # depend on how the steps were timed (a written-back record has them null).
        self.last_records["train"] = [{**r, "wall_time": None, "updates_per_s": None}
                                      for r in recs]
        self.reporter.records("train", recs)

    def _check_q_bounds(self, q_mean: np.ndarray, recs: list[dict]) -> None:
        """Mark each record whose row's mean Q left the bounds (``q_out_of_bounds``) and
        warn when a row leaves them (again)."""
        outside = records.q_out_of_bounds(q_mean, self.q_bounds) & ~self.div.diverged
        lo, hi = self.q_bounds
        for row, rec in enumerate(recs):
            rec["q_out_of_bounds"] = bool(outside[row])
        for row in np.flatnonzero(outside & ~self.q_outside):
            run_row = self.first_row + row
            self.reporter.message(
                f"warning: step {self.step}: mean Q {q_mean[row]:.4g} of row {run_row} "
                f"({records.run_name(self.grid[run_row // self.opts.seeds])}, seed "
                f"{run_row % self.opts.seeds}) is outside [{lo:.4g}, {hi:.4g}] "
                f"(the bounds of any return under the data's rewards) by more than "
                f"{records.Q_BOUNDS_MARGIN:.0%} of its width: the critic is running away")
        self.q_outside = outside

    def _status(self, chunk: dict, sizer: "chunks.ChunkSizer") -> None:
        """A status line: the last chunk's means over the live rows."""
        opts, live = self.opts, ~self.div.diverged
        self.last_status = time.perf_counter()
        diag = self._diagnostics()
        live_mean = lambda v: None if v is None else records.live_mean(
            np.asarray(v, float).reshape(self.rows, -1).mean(axis=1), live)
        measured = sizer.rate is not None
        self.reporter.status(Status(
            step=self.step, steps=opts.steps, updates_per_s=sizer.rate, rows=self.rows,
            critic_loss=live_mean(chunk.get("critic_loss")),
            q_mean=live_mean(chunk.get("q_mean")),
            q_spread=live_mean(diag.get("q_data_spread")),
            q_pi_spread=live_mean(diag.get("q_pi_spread")),
            alpha=live_mean(chunk.get("alpha")), score=finite_mean_std(self.scores),
            q_out_of_bounds=int(self.q_outside.sum()),
            pessimism_ratio=live_mean(diag.get("pessimism_ratio")),
            policy_std=live_mean(diag.get("policy_std")),
            entropy=live_mean(chunk.get("entropy")),
            q_start=live_mean(diag.get("start_q_pi_mean")),
            eta_seconds=(opts.steps - self.step) * sizer.seconds_per_step if measured else None,
            diverged=int(self.div.diverged.sum())))

    def _checkpoint(self) -> None:
        if self.step == self.checkpointed:
            return
        side = {}
        for name, window in self.windows.items():
            side.update(windows.to_arrays(window, name))
        self.procs.save_checkpoint(self.folder, self.step, self.state, {
            "step": self.step, "diverged": self.div.diverged.tolist(),
            "diverged_step": self.div.step.tolist(), "last_score": self.scores.tolist(),
            "last_eval": self.last_records["eval"], "last_train": self.last_records["train"]},
            side)
        self.checkpointed = self.step
