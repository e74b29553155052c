"""What a run folder holds, as plain data: file names, record schemas, the small pure
functions that build them, and the reader that reads a folder back (``load_runs`` ->
``Run``: evaluation history and training records per sweep point). The training loop
writes through this module and ``experiments.plot`` / ``campaign`` read through it, so
writer and reader cannot drift apart.

Rows of a seeded state: ``row = grid_index * seeds + seed_index`` -- every sweep value
shares the same S seed keys, so sweep values are compared on common random numbers.

Files of a run folder:

* ``config.json``: the run's identity (settings, data identity, evaluation settings) plus
  provenance (package versions, git commit, flags). See ``mimoq_jax.run``.
* ``metrics.jsonl``: one evaluation record per evaluation per agent (``EVAL_KEYS`` plus
  ``train/<metric>``, the means over the steps since the previous evaluation, and
  ``diag/<metric>`` at that step).
* ``train.jsonl``: one training record per agent every ``record_every`` steps
  (``TRAIN_KEYS`` plus ``train/<metric>``, the means over the steps since the previous
  training record, and ``diag/<metric>``; a diagnostic may be a list, e.g. per head).
  Windows are fixed in steps, so the records do not depend on how the steps were cut
  into chunks, nor on a resume (``mimoq_jax.windows``).
* ``summary.json``: the final scores per sweep point (``final_scores_summary``).
* ``lock``: held (``flock``) by the process that runs in the folder; it names that
  process (``mimoq_jax.run.FolderLock``).

A run of N processes (``mimoq_jax.distributed``) writes each process's records to its
own files: process 0's are the names above, process i's ``metrics.p<i>.jsonl`` and
``train.p<i>.jsonl`` (``part_file``); ``read_run_records`` merges them into the order a
one-process run writes (by step, then row).

Every file is strict JSON: a missing or non-finite number is ``null``
(``mimoq_jax.strict_json``); a reader takes ``null`` as NaN.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import warnings
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from mimoq_jax import strict_json
from mimoq_jax.atomic import atomic_path
from mimoq_jax.data.envs import split_env_name
from mimoq_jax.errors import UserError
from mimoq_jax.stats import finite_mean_std

CONFIG_FILE = "config.json"
EVAL_FILE = "metrics.jsonl"
TRAIN_FILE = "train.jsonl"
SUMMARY_FILE = "summary.json"
CHECKPOINT_DIR = "checkpoints"
LOCK_FILE = "lock"

# Keys every evaluation / training record has (besides train/* and diag/*).
EVAL_KEYS = ("step", "run", "hparams", "seed_index", "row", "returns", "return_mean",
             "normalized_score", "diverged", "diverged_step")
TRAIN_KEYS = ("step", "wall_time", "updates_per_s", "run", "hparams", "seed_index", "row",
              "diverged")

# Evaluation episode seeds are ``run seed * EVAL_SEED_STRIDE + step``: a prime stride keeps
# the evaluations of neighbouring run seeds from sharing episodes.
EVAL_SEED_STRIDE = 1_000_003


def run_name(hparams: dict[str, float]) -> str:
    """``{"beta": 0.1}`` -> ``"beta=0.1"``; no swept values -> ``"default"``."""
    return ",".join(f"{k}={v:g}" for k, v in sorted(hparams.items())) or "default"


def eval_seed(seed: int, step: int) -> int:
    """The evaluation seed at ``step``: a resumed run evaluates as an uninterrupted one."""
    return seed * EVAL_SEED_STRIDE + step


def jsonable(value: Any) -> Any:
    """A metric as JSON: a scalar as float, an array as a (nested) list of floats."""
    arr = np.asarray(value)
    return float(arr) if arr.ndim == 0 else arr.astype(float).tolist()


def part_file(name: str, process: int) -> str:
    """Process ``process``'s record file ``name``: the name itself for process 0 (and a
    one-process run), ``<stem>.p<process><suffix>`` for the others."""
    if process == 0:
        return name
    stem, dot, suffix = name.partition(".")
    return f"{stem}.p{process}{dot}{suffix}"


def part_paths(folder: Path, name: str) -> list[Path]:
    """Every process's file ``name`` that exists in ``folder``, process 0's first."""
    stem, dot, suffix = name.partition(".")
    pattern = re.compile(rf"{re.escape(stem)}\.p(\d+){re.escape(dot + suffix)}")
    numbered = sorted((int(m.group(1)), path) for path in folder.glob(f"{stem}.p*")
                      if (m := pattern.fullmatch(path.name)))
    main = folder / name
    return ([main] if main.is_file() else []) + [path for _, path in numbered]


def read_run_records(folder: Path, name: str) -> list[dict]:
    """The records of ``name`` (``EVAL_FILE`` or ``TRAIN_FILE``) of a run folder: one
    file as written, or every process's files merged into a one-process run's order."""
    parts = part_paths(Path(folder), name)
    recs = [r for path in parts for r in read_jsonl(path)]
    if len(parts) > 1:
        recs.sort(key=lambda r: (r["step"], r.get("row", 0)))
    return recs


def _row_fields(grid: list[dict], seeds: int, row: int) -> dict:
    hp = grid[row // seeds]
    return {"run": run_name(hp), "hparams": hp, "seed_index": row % seeds, "row": row}


def _metric_fields(row: int, train: dict, diag: dict) -> dict:
    return {**{f"train/{k}": jsonable(v[row]) for k, v in train.items()},
            **{f"diag/{k}": jsonable(v[row]) for k, v in diag.items()}}


def eval_records(step: int, grid: list[dict], seeds: int, returns: np.ndarray,
                 scores: np.ndarray, diverged: np.ndarray, diverged_step: np.ndarray,
                 train: dict, diag: dict, first_row: int = 0) -> list[dict]:
    """One evaluation record per row. ``returns (R, E)``, ``scores (R,)`` (NaN where
    diverged); ``train`` / ``diag`` map a metric to its ``(R, ...)`` values. The arrays
    hold rows ``first_row ...`` of the run (a process's own block)."""
    records = []
    for row in range(returns.shape[0]):
        records.append({"step": step, **_row_fields(grid, seeds, first_row + row),
                        "returns": returns[row].tolist(),
                        "return_mean": float(np.nanmean(returns[row]))
                        if np.isfinite(returns[row]).any() else math.nan,
                        "normalized_score": float(scores[row]),
                        "diverged": bool(diverged[row]),
                        "diverged_step": int(diverged_step[row]),
                        **_metric_fields(row, train, diag)})
    return records


def train_records(step: int, wall_time: float, updates_per_s: float | None,
                  grid: list[dict], seeds: int, diverged: np.ndarray, train: dict,
                  diag: dict, first_row: int = 0) -> list[dict]:
    """One training record per row: ``train`` the window's means, ``diag`` at ``step``;
    ``updates_per_s`` None before a chunk has been timed; rows from ``first_row``."""
    return [{"step": step, "wall_time": wall_time, "updates_per_s": updates_per_s,
             **_row_fields(grid, seeds, first_row + row), "diverged": bool(diverged[row]),
             **_metric_fields(row, train, diag)}
            for row in range(diverged.shape[0])]


class SkippedRecord(UserWarning):
    """A JSONL line that is not a record (cut short by a kill, or corrupted)."""


def read_jsonl(path: Path, warn: bool = True) -> list[dict]:
    """The records of a JSONL file. A line that is not a record (one cut short by a kill)
    is skipped, with a ``SkippedRecord`` warning naming the file and line when ``warn``."""
    records = []
    if not path.is_file():
        return records
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as e:
            rec, why = None, f"not JSON: {e.msg}"
        else:
            why = "not a record with a step"
        if isinstance(rec, dict) and "step" in rec:
            records.append(rec)
        elif warn:
            warnings.warn(SkippedRecord(f"{path}:{number}: skipped a corrupt record ({why})"),
                          stacklevel=2)
    return records


def truncate_jsonl(path: Path, last_step: int) -> None:
    """Keep only the records up to ``last_step`` (those past the checkpoint being resumed
    are written again by the resumed run, so none appears twice)."""
    if not path.exists():
        return
    # Quietly: the line a kill cut short is expected here, and dropped.
    kept = [strict_json.dumps(r) for r in read_jsonl(path, warn=False)
            if r["step"] <= last_step]
    with atomic_path(path) as tmp:
        tmp.write_text("".join(line + "\n" for line in kept))


def write_json(path: Path, obj: Any) -> None:
    """``obj`` as indented strict JSON (non-finite numbers as null), atomically."""
    with atomic_path(path) as tmp, open(tmp, "w") as f:
        f.write(strict_json.dumps(obj, indent=2, sort_keys=True) + "\n")


# ----------------------------------------------------------------------- divergence


@dataclasses.dataclass(frozen=True)
class Divergence:
    """Which rows diverged and when (``step`` is -1 for a healthy row). ``(R,)`` each."""

    diverged: np.ndarray
    step: np.ndarray

    @classmethod
    def none(cls, rows: int) -> "Divergence":
        return cls(np.zeros(rows, bool), np.full(rows, -1))


def divergence_threshold(rewards: np.ndarray, gamma: float, horizon: int) -> float:
    """Default ``q_divergence``: 1e6 x the largest |Q| the rewards allow."""
    r_max = max(float(np.max(np.abs(rewards))), 1e-8)
    return 1e6 * r_max * (1.0 / (1.0 - gamma) if gamma < 1.0 else horizon)


def q_bounds(rewards: np.ndarray, gamma: float, horizon: int,
             terminates: bool = False) -> tuple[float, float]:
    """Where any policy's discounted return, and so a sound Q, must lie:
    ``[r_min / (1 - gamma), r_max / (1 - gamma)]`` (``horizon`` steps of the reward instead
    when gamma = 1). Where episodes can end (``terminates``: the data has terminal rows) a
    return may be a single step's reward, so a positive r_min bounds Q from below by r_min
    itself, not by r_min / (1 - gamma) (and a negative r_max from above by r_max): on
    Hopper data whose every reward is positive a critic at 50 is sound, with r_min / (1 -
    gamma) at 80."""
    scale = 1.0 / (1.0 - gamma) if gamma < 1.0 else float(horizon)
    lo, hi = float(np.min(rewards)), float(np.max(rewards))
    if terminates:
        return min(lo, lo * scale), max(hi, hi * scale)
    return lo * scale, hi * scale


def has_terminals(data: dict) -> bool:
    """Whether any row of ``data`` (D4RL layout) ends its episode in a terminal state."""
    return bool(np.any(np.asarray(data.get("terminals", ())) != 0))


# How far outside ``q_bounds`` a mean Q may stray before the loop warns: a tenth of the
# bounds' width (a critic that is still fitting overshoots a little).
Q_BOUNDS_MARGIN = 0.1


def q_out_of_bounds(q_mean: np.ndarray, bounds: tuple[float, float]) -> np.ndarray:
    """Per row, whether ``q_mean (rows,)`` lies outside ``bounds`` by more than
    ``Q_BOUNDS_MARGIN`` of their width (NaN counts as outside)."""
    lo, hi = bounds
    margin = Q_BOUNDS_MARGIN * (hi - lo)
    q = np.asarray(q_mean, float)
    return ~((q >= lo - margin) & (q <= hi + margin))


def update_divergence(div: Divergence, train: dict, threshold: float, step: int
                      ) -> tuple[Divergence, np.ndarray]:
    """Mark rows whose chunk had a non-finite step or loss, or ``|Q|`` past ``threshold``.
    Returns the new state and the rows that diverged in this chunk. ``critic_loss`` and
    ``q_abs_max`` are judged where the agent has them (BC has no critic)."""
    bad = np.asarray(train["nonfinite"]) > 0
    if "critic_loss" in train:
        bad = bad | ~np.isfinite(train["critic_loss"])
    if "q_abs_max" in train:
        bad = bad | ~(np.asarray(train["q_abs_max"]) <= threshold)
    newly = bad & ~div.diverged
    return Divergence(div.diverged | bad, np.where(newly, step, div.step)), newly


# ---------------------------------------------------------------------------- summary


def final_scores_summary(grid: list[dict], seeds: int, scores: np.ndarray,
                         div: Divergence, step: int) -> dict:
    """Per sweep point: the last evaluation's scores, their finite mean / std, diverged
    seeds and the steps they diverged at."""
    runs = []
    for g, hp in enumerate(grid):
        sl = slice(g * seeds, (g + 1) * seeds)
        mean, std, _ = finite_mean_std(scores[sl])
        runs.append({"run": run_name(hp), "hparams": hp, "scores": scores[sl].tolist(),
                     "score_mean": mean, "score_std": std,
                     "diverged_seeds": [int(i) for i in np.flatnonzero(div.diverged[sl])],
                     "diverged_steps": [int(s) for s in div.step[sl] if s >= 0]})
    return {"step": step, "runs": runs}


def live_mean(values: np.ndarray, live: np.ndarray) -> float:
    """Mean over the live rows (NaN when none is): what a status line shows."""
    values = np.asarray(values, float)
    return float(np.mean(values[live])) if live.any() else math.nan


def group_by(records: Iterable[dict], key: str) -> dict[Any, list[dict]]:
    """Records grouped by ``key`` in order of first appearance."""
    out: dict[Any, list[dict]] = {}
    for r in records:
        out.setdefault(r.get(key), []).append(r)
    return out


def process_seconds(train: Iterable[dict], seed_index: int | None = None) -> float:
    """Seconds of process wall time over these training records: each lane's (``seed_index``)
    stretches summed, then every lane's (``seed_index`` None) or that one lane's.
    ``wall_time`` counts from its process's start, so where it falls back (a resume) a new
    stretch begins; time after a run's last checkpoint that a kill threw away is not in the
    records."""
    total, last = 0.0, {}
    for rec in train:
        lane, wall = rec.get("seed_index", 0), rec.get("wall_time")
        if not isinstance(wall, (int, float)) or (seed_index is not None
                                                  and lane != seed_index):
            continue
        if lane in last and wall < last[lane]:
            total += last[lane]
        last[lane] = wall
    return total + sum(last.values())


# ------------------------------------------------------------------ a run folder read back


@dataclasses.dataclass
class Run:
    """One (folder, sweep point) read back.

    ``steps (T,)`` evaluation steps ascending, ``seeds (S,)``, ``scores (T, S)`` normalised
    (NaN: diverged or missing), ``final`` the last evaluation's records by seed index,
    ``train`` its training records (``train.jsonl``) in file order. A run trained without
    evaluations (``--eval_episodes=0``) has ``T = 0`` and its seeds from ``train``.
    ``label`` names the folder as the reader was given it.
    """

    folder: Path
    label: str
    run: str
    env_name: str
    algo: str
    source: str
    steps: np.ndarray
    seeds: np.ndarray
    scores: np.ndarray
    final: dict[int, dict]
    train: list[dict] = dataclasses.field(default_factory=list)
    # Set for a campaign run merged from ``<row>/<set>/seed<i>`` folders: ``folder`` is then
    # its first seed's folder (the one whose ``config.json`` describes the row).
    row: str | None = None
    set_name: str | None = None

    @property
    def env(self) -> str:
        return split_env_name(self.env_name)[0]

    @property
    def dataset(self) -> str:
        return split_env_name(self.env_name)[1]

    @property
    def name(self) -> str:
        """``label`` plus the sweep point where it is not ``default``."""
        return self.label if self.run == "default" else f"{self.label} [{self.run}]"

    @property
    def final_scores(self) -> np.ndarray:
        """``(S,)``: the last evaluation's scores (NaN without evaluations)."""
        return self.scores[-1] if self.steps.size else np.full(self.seeds.size, np.nan)

    @property
    def last_step(self) -> int:
        """The last evaluation's step; without evaluations the last training record's."""
        if self.steps.size:
            return int(self.steps[-1])
        return max((int(r["step"]) for r in self.train), default=0)

    @property
    def diverged_seeds(self) -> list[tuple[int, int]]:
        """``(seed index, step it diverged at)`` for seeds marked diverged at the end."""
        return [(s, int(r.get("diverged_step", -1))) for s, r in sorted(self.final.items())
                if r.get("diverged")]


def has_records(folder: Path) -> bool:
    """Whether ``folder`` holds a run's evaluation or training records (process 0's)."""
    return any((folder / name).is_file() for name in (EVAL_FILE, TRAIN_FILE))


def metric_folders(run_dir: Path) -> list[Path]:
    """The run folders under ``run_dir`` (folders holding a run's records): itself, then
    ``K<k>/`` sub-folders in increasing k; failing both, every folder below it that holds
    records (a root of run folders), in path order."""
    if run_dir.is_file():
        raise UserError(f"{run_dir}: is a file, not a run folder; give the folder that holds "
                        f"{EVAL_FILE} or {TRAIN_FILE} (e.g. {run_dir.parent})")
    if not run_dir.is_dir():
        raise UserError(f"{run_dir}: no such run folder")
    found = [run_dir] if has_records(run_dir) else []
    subs = [p for p in run_dir.iterdir() if p.is_dir() and re.fullmatch(r"K\d+", p.name)
            and has_records(p)]
    found += sorted(subs, key=lambda p: int(p.name[1:]))
    if not found:
        found = nested_run_folders(run_dir)
    if not found:
        raise UserError(f"{run_dir}: not a run folder (no {EVAL_FILE} or {TRAIN_FILE}, nor "
                        "K<k>/ sub-folders or run folders below it holding them)")
    return found


def nested_run_folders(root: Path) -> list[Path]:
    """Every folder below ``root`` holding a run's records, skipping hidden folders (a
    copy still being made is a hidden temporary folder) and checkpoints."""
    found = set()
    for name in (EVAL_FILE, TRAIN_FILE):
        for path in root.rglob(name):
            rel = path.parent.relative_to(root).parts
            if path.is_file() and not any(p.startswith(".") or p == CHECKPOINT_DIR
                                          for p in rel):
                found.add(path.parent)
    return sorted(found, key=lambda p: [_natural(x) for x in p.relative_to(root).parts])


def _natural(part: str) -> tuple:
    """``seed10`` after ``seed9``: digit runs compare as numbers."""
    return tuple(int(x) if x.isdigit() else x for x in re.split(r"(\d+)", part))


def run_config(folder: Path) -> dict:
    """A run folder's ``config.json`` ({} when it has none). One that is not a JSON object
    is a ``UserError`` naming the file: a reader must not take it for a run of unknown
    settings."""
    path = Path(folder) / CONFIG_FILE
    try:
        text = path.read_text()
    except FileNotFoundError:
        return {}
    except OSError as e:
        raise UserError(f"{path}: cannot be read ({e.strerror})") from None
    try:
        cfg = json.loads(text)
    except json.JSONDecodeError as e:
        raise UserError(f"{path}: corrupt run config, not JSON ({e.msg} at line {e.lineno}, "
                        f"column {e.colno})") from None
    if not isinstance(cfg, dict):
        raise UserError(f"{path}: corrupt run config, a JSON {type(cfg).__name__} where "
                        "an object is written")
    return cfg


def config_value(cfg: Any, *keys: str) -> Any:
    """``cfg[k1][k2]...`` of a run config, None where a level is missing or not an object."""
    for k in keys:
        cfg = cfg.get(k) if isinstance(cfg, dict) else None
    return cfg


def folder_facts(folder: Path) -> tuple[str, str, str]:
    """(env name, algo, data source) of a run folder, as its ``config.json`` records them
    (beside the identity, and in it); ``unknown`` where absent."""
    cfg = run_config(folder)
    ident = cfg.get("identity") if isinstance(cfg.get("identity"), dict) else {}
    config = ident.get("config") if isinstance(ident.get("config"), dict) else {}
    env = cfg.get("env") or ident.get("env") or "unknown"
    algo = cfg.get("algo") or config.get("algo") or "unknown"
    source = cfg.get("source") or ident.get("source") or "unknown"
    return str(env), str(algo), str(source)


def _score(rec: dict) -> float:
    try:
        value = rec.get("normalized_score")
        return math.nan if value is None else float(value)
    except (TypeError, ValueError):
        return math.nan


def load_folder(folder: Path, label: str) -> list[Run]:
    """Every sweep point recorded in ``folder``, in order of first appearance: those of its
    evaluation records, or -- a run trained without evaluations -- of its training records
    (each then a ``Run`` with no evaluation steps)."""
    # Every process's files of a multi-process run, merged (one file otherwise).
    evals = read_run_records(folder, EVAL_FILE)
    train_recs = read_run_records(folder, TRAIN_FILE)
    if not evals and not train_recs:
        raise UserError(f"{folder}: {EVAL_FILE} and {TRAIN_FILE} hold no records")
    env_name, algo, source = folder_facts(folder)
    train = group_by(train_recs, "run")
    points = group_by(evals, "run") if evals else {name: [] for name in train}
    runs = []
    for key, recs in points.items():
        seeded = recs or train[key]
        steps = np.array(sorted({int(r["step"]) for r in recs}), dtype=int)
        seeds = np.array(sorted({int(r.get("seed_index", 0)) for r in seeded}), dtype=int)
        t_of = {s: i for i, s in enumerate(steps)}
        s_of = {s: i for i, s in enumerate(seeds)}
        scores = np.full((steps.size, seeds.size), np.nan)
        final: dict[int, dict] = {}
        for r in recs:
            step, seed = int(r["step"]), int(r.get("seed_index", 0))
            scores[t_of[step], s_of[seed]] = _score(r)
            if step == steps[-1]:
                final[seed] = r
        runs.append(Run(folder, label, str(key or "default"), env_name, algo, source, steps,
                        seeds, scores, final, train.get(key, [])))
    return runs


def load_runs(run_dirs: list[str]) -> list[Run]:
    """All runs of all RUN_DIRs (a folder below one labelled ``RUN_DIR/<its path below>``,
    e.g. ``RUN_DIR/K<k>``)."""
    runs = []
    for arg in run_dirs:
        base = Path(arg)
        for folder in metric_folders(base):
            label = (arg.rstrip("/") if folder == base
                     else f"{arg.rstrip('/')}/{folder.relative_to(base).as_posix()}")
            runs.extend(load_folder(folder, label))
    return runs
