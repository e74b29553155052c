"""The results tables made from run folders read back (``records.load_runs`` -> ``Run``:
one (folder, sweep point), evaluation history ``(T, S)`` and the training records of
``train.jsonl``). Tables group runs by algorithm, dataset and hyper-parameters
and put algorithms side by side; the paper's Table 2 number stands beside ours only for
genuine D4RL data (``config.json``'s ``source == "d4rl"``), and a setting whose every seed
diverged reads "diverged", not a blank.

Run folders nested under a root are found (``<root>/<row>/<set>/seed<i>``, the results
campaign's layout); ``merge_seed_folders`` makes one ``Run`` per ``<row>/<set>`` of its
``seed<i>`` folders, and ``campaign_markdown`` tables them per set beside the data's own
level (``data.levels.DataLevel``: the behaviour policy's normalised return, per part for a
mixed set).
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np

from experiments.campaign_queue import ROW_BY_NAME, VERDICT_BARS, VERDICT_ROW
from mimoq_jax.data.envs import DATASETS, ENVS, split_env_name
from mimoq_jax.data.levels import DataLevel, data_own_score, run_data_level
from mimoq_jax.records import Run, config_value, process_seconds, run_config
from mimoq_jax.stats import finite_mean_std

# Paper Table 2, "OURS" (3M steps, 4 seeds, D4RL *-v2 data).
PAPER_TABLE2: dict[str, dict[str, float]] = {
    "halfcheetah": {"random": 31.5, "medium": 68.6, "medium-replay": 59.9,
                    "medium-expert": 100.9, "expert": 105.4},
    "hopper": {"random": 31.3, "medium": 93.2, "medium-replay": 102.9,
               "medium-expert": 111.6, "expert": 107.8},
    "walker2d": {"random": 21.3, "medium": 92.2, "medium-replay": 100.6,
                 "medium-expert": 112.9, "expert": 112.7},
}

# (record key, column title, how seeds combine): spreads averaged over live seeds; |Q| max
# the worst live seed's, read as "how close to diverging".
DIAGNOSTICS: tuple[tuple[str, str, str], ...] = (
    ("diag/q_data_spread", "Q spread (data)", "mean"),
    ("diag/q_pi_spread", "Q spread (pi)", "mean"),
    ("diag/ood_spread_gap", "OOD gap", "mean"),
    ("train/q_abs_max", "max abs Q", "max"),
)


def paper_score(env: str, dataset: str) -> float | None:
    return PAPER_TABLE2.get(env, {}).get(dataset)


def paper(run: Run) -> float | None:
    """The paper's Table 2 number for ``run``'s dataset, for genuine D4RL data only."""
    return paper_score(run.env, run.dataset) if run.source == "d4rl" else None


def order_key(env_name: str) -> tuple:
    env, dataset = split_env_name(env_name)
    return (ENVS.index(env) if env in ENVS else len(ENVS),
            DATASETS.index(dataset) if dataset in DATASETS else len(DATASETS), env_name)


SEED_FOLDER = re.compile(r"seed(\d+)")


def _seed_folder_index(run: Run) -> int | None:
    """``i`` for a single-seed, unswept run in a folder ``seed<i>`` (the campaign's)."""
    m = SEED_FOLDER.fullmatch(run.folder.name)
    if m and run.run == "default" and run.seeds.size == 1 and run.label.endswith(
            "/" + run.folder.name):
        return int(m.group(1))
    return None


def merge_seed_folders(runs: list[Run]) -> list[Run]:
    """One run per ``<row>/<set>`` of the ``<row>/<set>/seed<i>`` folders among ``runs``
    (seed index ``i``, ``row`` and ``set_name`` from the path); other runs as they are,
    in their order. Folders of one parent that disagree on env or algorithm stay apart."""
    groups: OrderedDict[Any, list[tuple[int, Run]]] = OrderedDict()
    for r in runs:
        i = _seed_folder_index(r)
        key = (r.folder.parent, r.env_name, r.algo) if i is not None else id(r)
        groups.setdefault(key, []).append((i, r))
    return [members[0][1] if members[0][0] is None else _merged(members)
            for members in groups.values()]


def _merged(members: list[tuple[int, Run]]) -> Run:
    members = sorted(members, key=lambda m: m[0])
    first = members[0][1]
    steps = np.array(sorted({int(s) for _, r in members for s in r.steps}), dtype=int)
    t_of = {s: t for t, s in enumerate(steps)}
    scores = np.full((steps.size, len(members)), np.nan)
    final, train = {}, []
    for j, (i, r) in enumerate(members):
        scores[[t_of[int(s)] for s in r.steps], j] = r.scores[:, 0]
        final[i] = next(iter(r.final.values()), {})
        train += [{**rec, "seed_index": i} for rec in r.train]
    parent = first.label[:-len(first.folder.name) - 1]
    return dataclasses.replace(
        first, label=parent, steps=steps, seeds=np.array([i for i, _ in members]),
        scores=scores, final=final, train=train, row=first.folder.parent.parent.name,
        set_name=first.folder.parent.name)


def mean_std_over_seeds(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per row of ``values (T, S)``: mean and std over its finite entries (NaN if none)."""
    stats = [finite_mean_std(row)[:2] for row in np.asarray(values, float)]
    return np.array([m for m, _ in stats]), np.array([s for _, s in stats])


# --------------------------------------------------------------------------- tables


def fmt_score(run: Run) -> str:
    """``mean ± std`` over the live seeds; ``diverged`` when every seed diverged; ``no
    evaluations`` for a run trained without them."""
    if not run.steps.size:
        return "no evaluations"
    mean, std, n = finite_mean_std(run.final_scores)
    if n == 0:
        return "diverged" if run.diverged_seeds else "—"
    return f"{mean:.1f} ± {std:.1f}"


def _fmt_paper(value: float | None) -> str:
    return "—" if value is None else f"{value:.1f}"


def variants(runs: list[Run]) -> dict[int, str]:
    """Each run's name within its dataset: algorithm, ``K<k>`` sub-folder, sweep point;
    the folder too where that would not tell two runs apart."""
    def short(r: Run) -> str:
        tag = r.folder.name if re.fullmatch(r"K\d+", r.folder.name) and r.label.endswith(
            "/" + r.folder.name) else ""
        return " ".join(p for p in (r.algo, tag, "" if r.run == "default" else r.run) if p)

    cells = [(r.env_name, short(r)) for r in runs]
    clash = len(set(cells)) < len(cells)
    return {id(r): (f"{short(r)} ({r.label})" if clash else short(r)) for r in runs}


def table2_rows(runs: list[Run]) -> str:
    """Table 2 as one row per env x dataset x variant (algorithms side by side)."""
    names = variants(runs)
    lines = ["| env | dataset | data | run | step | ours | seeds | paper (D4RL) | data's own |",
             "| --- | --- | --- | --- | ---: | ---: | ---: | ---: | ---: |"]
    own: dict[Path, float | None] = {}
    for r in sorted(runs, key=lambda r: order_key(r.env_name)):
        n = finite_mean_std(r.final_scores)[2]
        if r.folder not in own:
            own[r.folder] = data_own_score(r.folder)
        lines.append(f"| {r.env} | {r.dataset or '—'} | {r.source} | {names[id(r)]} | "
                     f"{r.last_step} | {fmt_score(r)} | {n}/{r.seeds.size} | "
                     f"{_fmt_paper(paper(r))} | {_fmt_paper(own[r.folder])} |")
    return "\n".join(lines)


def table2_grid(runs: list[Run]) -> str:
    """Table 2 as in the paper: rows env x variant, an (ours, paper) pair per dataset."""
    names = variants(runs)
    datasets = [d for d in DATASETS if any(r.dataset == d for r in runs)]
    datasets += sorted({r.dataset for r in runs} - set(datasets))
    lines = ["| env | " + " | ".join(f"{d or '?'} (ours) | {d or '?'} (paper, D4RL)"
                                    for d in datasets) + " |",
             "| --- |" + " ---: | ---: |" * len(datasets)]
    rows: OrderedDict[tuple[str, str], dict[str, Run]] = OrderedDict()
    for r in sorted(runs, key=lambda r: order_key(r.env_name)[0]):
        rows.setdefault((r.env, names[id(r)]), {})[r.dataset] = r
    multi = len({v for _, v in rows}) > 1
    for (env, variant), cells in rows.items():
        parts = [f"{fmt_score(cells[d]) if d in cells else ''} | "
                 f"{_fmt_paper(paper(cells[d]) if d in cells else None)}" for d in datasets]
        lines.append(f"| {f'{env} ({variant})' if multi else env} | " + " | ".join(parts) + " |")
    return "\n".join(lines)


def averages(runs: list[Run]) -> list[str]:
    """Per variant: our mean over the D4RL datasets it covers, the paper's on the same."""
    names = variants(runs)
    out = []
    for variant in dict.fromkeys(names[id(r)] for r in runs):
        pairs = [(finite_mean_std(r.final_scores)[0], paper(r)) for r in runs
                 if names[id(r)] == variant and paper(r) is not None]
        pairs = [(m, p) for m, p in pairs if not math.isnan(m)]
        if pairs:
            out.append(f"- {variant}: ours {np.mean([m for m, _ in pairs]):.1f}, paper "
                       f"{np.mean([p for _, p in pairs]):.1f} ({len(pairs)} dataset(s))")
    if out:
        out[:0] = ["Average over the D4RL datasets each run covers, the paper's on the same "
                   "ones (its average over all 15 is 83.6):", ""]
    return out


def _combine(values: list, how: str) -> float:
    v = np.asarray([x for x in values if isinstance(x, (int, float))], float)
    v = v[np.isfinite(v)]
    return math.nan if not v.size else float(np.max(v) if how == "max" else np.mean(v))


def per_run_table(runs: list[Run]) -> str:
    """Every run: final score, per-seed scores, diverged seeds, diagnostics."""
    head = ["folder", "algo", "run", "dataset", "step", "score", "seeds", "per seed",
            "diverged"] + [title for _, title, _ in DIAGNOSTICS]
    lines = ["| " + " | ".join(head) + " |",
             "| --- | --- | --- | --- | ---: | ---: | ---: | --- | --- |"
             + " ---: |" * len(DIAGNOSTICS)]
    for r in runs:
        n = finite_mean_std(r.final_scores)[2]
        diverged = dict(r.diverged_seeds)
        per_seed = ", ".join("div" if int(s) in diverged else
                             ("—" if not math.isfinite(x) else f"{x:.1f}")
                             for s, x in zip(r.seeds, r.final_scores))
        div = ", ".join(f"seed {s} at {step}" if step >= 0 else f"seed {s}"
                        for s, step in diverged.items()) or "none"
        live = [rec for s, rec in r.final.items() if s not in diverged]
        diag = [_combine([rec.get(key, math.nan) for rec in live], how)
                for key, _, how in DIAGNOSTICS]
        lines.append(f"| {r.label} | {r.algo} | {r.run} | {r.env_name} | {r.last_step} | "
                     f"{fmt_score(r)} | {n}/{r.seeds.size} | {per_seed} | {div} | "
                     + " | ".join("—" if math.isnan(d) else f"{d:.3g}" for d in diag) + " |")
    return "\n".join(lines)


# --------------------------------------------------------------- the campaign's tables


def _fmt1(value: float | None) -> str:
    """One decimal; ``—`` for none; no ``-0.0`` (a random part's level rounds to it)."""
    if value is None or not math.isfinite(value):
        return "—"
    text = f"{value:.1f}"
    return "0.0" if text == "-0.0" else text


def best_evaluation(run: Run) -> tuple[float, int] | None:
    """(mean over live seeds, step) at the evaluation where that mean is highest."""
    mean, _ = mean_std_over_seeds(run.scores)
    if not np.isfinite(mean).any():
        return None
    t = int(np.nanargmax(mean))
    return float(mean[t]), int(run.steps[t])


def _nets(config: dict) -> str:
    """``2×256`` (critic and actor alike) or ``critic 2×256, actor 3×256``."""
    def size(dims: Any) -> str:
        dims = list(dims or [])
        if not dims:
            return "?"
        return f"{len(dims)}×{dims[0]}" if len(set(dims)) == 1 else "×".join(map(str, dims))
    critic, actor = size(config.get("hidden_dims")), size(config.get("actor_hidden_dims"))
    return critic if critic == actor else f"critic {critic}, actor {actor}"


@dataclasses.dataclass(frozen=True)
class _SetFacts:
    """What a set's section header says, from its runs' records."""

    file: str
    env: str
    gym_id: str
    level: DataLevel | None


def _set_facts(runs: list[Run]) -> _SetFacts:
    cfg = run_config(runs[0].folder)
    path = config_value(cfg, "identity", "data", "path")
    level = next((lvl for lvl in (run_data_level(r.folder) for r in runs) if lvl), None)
    return _SetFacts(Path(path).name if isinstance(path, str) else "?", runs[0].env_name,
                     str(config_value(cfg, "identity", "evaluation", "env", "gym_id") or "?"),
                     level)


def data_level_text(level: DataLevel | None) -> str:
    """The data's own level in words: the whole file's, then each part's."""
    if level is None:
        return ("The data's own level: not available (its file is not readable here and "
                "no level of it is stored).")
    text = (f"The data's own level (D4RL-normalised mean return of its complete episodes): "
            f"**{_fmt1(level.score)}** over {level.episodes} episodes")
    if len(level.parts) > 1:
        text += "; its parts, in storage order: " + "; ".join(
            f"{p.role} `{p.name}` ({100 * p.fraction:.0f} % of transitions, "
            f"{p.episodes} episodes) **{_fmt1(p.score)}**" for p in level.parts)
    return text + "."


def _budget(run: Run, budget: int | None, most: int) -> str:
    reached = run.last_step
    text = f"{reached:,}" if budget in (None, reached) else f"{reached:,} of {budget:,}"
    return text + (" (reduced)" if (budget or reached) < most else "")


# The campaign's score (DESIGN §6): per seed the mean of its evaluations in the last 50k
# steps of the run, then mean ± std over seeds; a single final evaluation swings by 50+
# points between evaluations on these sets, for every method.
SCORE_WINDOW = 50_000


def window_scores(run: Run, window: int = SCORE_WINDOW) -> np.ndarray:
    """Per seed ``(S,)``: the mean of its finite evaluations at steps ``> last - window``
    (NaN for a seed with none)."""
    last = run.last_step
    rows = run.scores[np.asarray(run.steps) > last - window]
    out = np.full(run.seeds.size, np.nan)
    for j in range(run.seeds.size):
        finite = rows[:, j][np.isfinite(rows[:, j])]
        if finite.size:
            out[j] = finite.mean()
    return out


def fmt_values(values: np.ndarray) -> str:
    """``mean ± std`` over the finite ``values`` (ddof 0); ``—`` when none."""
    mean, std, n = finite_mean_std(np.asarray(values, float))
    return "—" if n == 0 else f"{mean:.1f} ± {std:.1f}"


def _series(train: list[dict], seed: int, key: str) -> tuple[np.ndarray, np.ndarray]:
    """``(steps, values)`` of one training metric of one seed, in step order."""
    pts = sorted((int(r["step"]), float(r[key])) for r in train
                 if int(r.get("seed_index", 0)) == seed and isinstance(r.get(key), (int, float)))
    return np.array([p[0] for p in pts]), np.array([p[1] for p in pts])


def _at(steps: np.ndarray, values: np.ndarray, step: int) -> float:
    """The value recorded at the last step ``<= step`` (NaN before the first)."""
    i = int(np.searchsorted(steps, step, side="right")) - 1
    return float(values[i]) if i >= 0 else math.nan


def health_window(end: int, window: int = SCORE_WINDOW) -> int:
    """How far back from ``end`` the health criteria look: the score's window, or the
    run's second half where the run is shorter than two windows (a reduced budget: CQL
    50k, PBRL 20k), whose window would otherwise start at its first records, where any
    critic is still learning."""
    return min(window, end // 2)


def critic_health(run: Run, seed: int, q_max: float | None,
                  window: int = SCORE_WINDOW) -> list[str]:
    """The health criteria (DESIGN §6) one seed of ``run`` fails, from its training
    records, over ``health_window`` of its last record: ``0 < Q <= q_max`` at every record
    of the window (``q_max`` = r_max / (1 - gamma), skipped when unknown);
    ``|Q(end) / Q(end - window)| <= 1.5``, and Q inside ``[1/1.5, 1.5]`` times its
    window-start value at every record of the window, the end included (stricter than
    DESIGN's end-to-start ratio: a fall and recovery inside it, or a fall at its end); the
    critic loss not rising over the window (its mean over the window's last tenth at most
    1.5x its mean over the first tenth); ``|Δ ln α| < 1`` over the window (where the
    algorithm has an α). Empty: healthy; ``["no records"]`` when the run has no training
    records for the seed."""
    steps, q = _series(run.train, seed, "train/q_mean")
    if not steps.size:
        return ["no records"]
    end = int(steps[-1])
    window = health_window(end, window)
    mid = end - window
    in_window = steps > mid
    failing = []
    q_end, q_mid = float(q[-1]), _at(steps, q, mid)
    if not q_end > 0:
        failing.append(f"Q {q_end:.3g} <= 0")
    elif q_max is not None and q_end > q_max:
        failing.append(f"Q {q_end:.3g} > {q_max:.3g}")
    else:
        # The bounds hold over the window, not at its end alone: a critic above the
        # largest return the rewards allow for most of the window, back under it by the
        # end, has overestimated all along.
        low = np.flatnonzero(in_window & ~(q > 0))
        high = (np.flatnonzero(in_window & (q > q_max)) if q_max is not None
                else np.array([], int))
        if low.size:
            i = low[np.argmin(q[low])]
            failing.append(f"Q {q[i]:.3g} <= 0 at {int(steps[i]) // 1000}k")
        elif high.size:
            i = high[np.argmax(q[high])]
            failing.append(f"Q {q[i]:.3g} > {q_max:.3g} at {int(steps[i]) // 1000}k "
                           f"({high.size} of {int(in_window.sum())} records)")
    if math.isfinite(q_mid) and q_mid != 0 and abs(q_end / q_mid) > 1.5:
        failing.append(f"Q x{q_end / q_mid:.2g} over the last {window // 1000}k")
    elif math.isfinite(q_mid) and q_mid > 0:
        # A fall and a recovery inside the window leave the end-to-start ratio in bounds,
        # and that ratio has no lower bound, so the end record is tested here as well
        # (unless the sign test above has already named it).
        inside = in_window & ((steps < end) | (q_end > 0))
        ratio = q[inside] / q_mid
        off = np.flatnonzero((ratio < 1 / 1.5) | (ratio > 1.5))
        if off.size:
            i = off[np.argmax(np.abs(np.log(np.abs(ratio[off]) + 1e-12)))]
            failing.append(f"Q x{ratio[i]:.2g} at {int(steps[inside][i]) // 1000}k")
    ls, loss = _series(run.train, seed, "train/critic_loss")
    tenth = window // 10
    first = loss[(ls > mid) & (ls <= mid + tenth)]
    last = loss[ls > end - tenth]
    if first.size and last.size and last.mean() > 1.5 * first.mean():
        failing.append(f"critic loss x{last.mean() / first.mean():.2g}")
    als, alpha = _series(run.train, seed, "train/alpha")
    if als.size and alpha[-1] > 0:
        a_mid = _at(als, alpha, mid)
        if a_mid > 0 and abs(math.log(alpha[-1]) - math.log(a_mid)) >= 1:
            failing.append(f"Δln α {math.log(alpha[-1]) - math.log(a_mid):+.2g}")
    return failing


def _q_max(config: dict) -> float | None:
    """r_max / (1 - gamma) as the run recorded it (``q_bounds``), else None."""
    bounds = config.get("q_bounds")
    try:
        return float(bounds[1])
    except (TypeError, ValueError, IndexError, KeyError):
        return None


def health_text(run: Run, config: dict) -> str:
    """``ok`` when every seed is healthy, else each failing seed's criteria; the span
    looked at is named where it is shorter than the score's window."""
    q_max = _q_max(config)
    if not any(r.get("train/q_mean") is not None for r in run.train):
        return "— (no critic)"
    bad = []
    for seed in run.seeds:
        failing = critic_health(run, int(seed), q_max)
        if failing:
            bad.append(f"s{int(seed)}: " + ", ".join(failing))
    text = "ok" if not bad else "; ".join(bad)
    window = health_window(max(int(r["step"]) for r in run.train))
    span = f"last {window / 1000:g}k"  # unless a failing criterion's text says it already
    return f"{text} ({span})" if window < SCORE_WINDOW and span not in text else text


def wall_hours(run: Run) -> float:
    """Hours the run's processes took over its kept training records, every seed's summed
    (``records.process_seconds``)."""
    return process_seconds(run.train) / 3600


def campaign_set_table(runs: list[Run]) -> str:
    """One set's rows: the score (the last-50k mean, mean ± std over seeds), the final
    evaluation and the best one (mean over seeds) with its step, critic health, the steps
    reached (``reduced`` below the set's largest budget), nets, K, wall hours."""
    configs = {id(r): run_config(r.folder) for r in runs}
    budgets = {id(r): configs[id(r)].get("steps") for r in runs}
    most = max(int(budgets[id(r)] or r.last_step) for r in runs)
    lines = ["| row | algo | score: last-50k mean | final | seeds | best eval (mean) | "
             "best at step | critic health | steps | nets | K | wall (h) |",
             "| --- | --- | ---: | ---: | ---: | ---: | ---: | --- | ---: | --- | ---: | ---: |"]
    for r in sorted(runs, key=lambda r: r.row or ""):
        cfg = config_value(configs[id(r)], "identity", "config") or {}
        best = best_evaluation(r)
        n = finite_mean_std(r.final_scores)[2]
        lines.append(
            f"| {r.row} | {r.algo} | **{fmt_values(window_scores(r))}** | {fmt_score(r)} | "
            f"{n}/{r.seeds.size} | {_fmt1(best[0]) if best else '—'} | "
            f"{f'{best[1]:,}' if best else '—'} | {health_text(r, configs[id(r)])} | "
            f"{_budget(r, budgets[id(r)], most)} | {_nets(cfg)} | "
            f"{cfg.get('num_members', '?')} | {wall_hours(r):.1f} |")
    return "\n".join(lines)


def campaign_sets(runs: list[Run]) -> OrderedDict[str, list[Run]]:
    """Campaign runs by set, sets in env-and-dataset order."""
    by_set: dict[str, list[Run]] = {}
    for r in runs:
        by_set.setdefault(r.set_name or "?", []).append(r)
    return OrderedDict(sorted(by_set.items(),
                              key=lambda kv: (order_key(kv[1][0].env_name), kv[0])))


def campaign_overview(sets: OrderedDict[str, list[Run]], facts: dict[str, _SetFacts]) -> str:
    """Rows x sets, the score (last-50k mean, mean ± std over seeds), under the data's
    line to beat."""
    rows = sorted({r.row or "?" for runs in sets.values() for r in runs})
    lines = ["| row | " + " | ".join(sets) + " |", "| --- |" + " ---: |" * len(sets)]
    refs = [facts[s].level.reference if facts[s].level else None for s in sets]
    lines.append("| *data (best part)* | " + " | ".join(
        f"*{_fmt1(ref[1])}*" if ref else "—" for ref in refs) + " |")
    for row in rows:
        cells = []
        for runs in sets.values():
            mine = [r for r in runs if r.row == row]
            cells.append(f"{fmt_values(window_scores(mine[0]))} (n={mine[0].seeds.size})"
                         if mine else "")
        lines.append(f"| {row} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _seeds_needed(row: str, set_name: str, run: Run) -> int:
    """The seeds the queue gives ``row`` on ``set_name`` (a row outside the queue: the
    seeds it has)."""
    known = ROW_BY_NAME.get(row)
    return known.seeds_on(set_name) if known else int(run.seeds.size)


def _row_score(run: Run, row: str, set_name: str) -> tuple[float, int, int]:
    """(mean of the per-seed last-50k means, seeds with a score, seeds needed)."""
    mean, _, n = finite_mean_std(window_scores(run))
    return mean, n, _seeds_needed(row, set_name, run)


def verdict_cell(mine: tuple[float, int, int], bar: tuple[float, int, int] | None,
                 relation: str) -> str:
    """``mine`` against ``bar`` (each ``_row_score``'s triple; the data's level has no
    seeds, ``(score, 0, 0)``): the two scores, the difference, and ``met``, ``not met``, or
    ``pending`` while either has fewer seeds than it needs (the bar's count named when it is
    the one short); ``—`` when the bar row has no runs, ``no score`` when a side has none."""
    if bar is None:
        return "—"
    (a, n, need), (b, bn, bneed) = mine, bar
    if not (math.isfinite(a) and math.isfinite(b)):
        return "no score (every seed of one side diverged)"
    holds = a > b if relation == ">" else a >= b
    if bn < bneed:
        state = f"pending (bar: {bn} of {bneed} seeds)"
    elif n < need:
        state = "pending"
    else:
        state = "met" if holds else "not met"
    return f"{a:.1f} vs {b:.1f} ({a - b:+.1f}): {state}"


def campaign_verdict(sets: OrderedDict[str, list[Run]], facts: dict[str, _SetFacts]) -> str:
    """The recommended row (``VERDICT_ROW``) against each of ``VERDICT_BARS`` per set,
    with its critic health over every seed; empty when the row has no runs."""
    lines = []
    for name, runs in sets.items():
        by_row = {r.row: r for r in runs}
        run = by_row.get(VERDICT_ROW)
        if run is None:
            continue
        mine = _row_score(run, VERDICT_ROW, name)
        cells = []
        for bar, relation in VERDICT_BARS:
            if bar == "data":
                ref = facts[name].level.reference if facts[name].level else None
                score = None if ref is None else (ref[1], 0, 0)
            else:
                score = (_row_score(by_row[bar], bar, name) if bar in by_row else None)
            cells.append(verdict_cell(mine, score, relation))
        lines.append(f"| {name} | {mine[1]} of {mine[2]} | "
                     f"{health_text(run, run_config(run.folder))} | " + " | ".join(cells) + " |")
    if not lines:
        return ""
    head = " | ".join(f"{relation} {'data (best part)' if bar == 'data' else bar}"
                      for bar, relation in VERDICT_BARS)
    return "\n".join([f"| set | seeds | critic health | {head} |",
                      "| --- | ---: | --- |" + " --- |" * len(VERDICT_BARS), *lines])


# A head-to-head gap counts as a win or a loss only beyond both margins: twice the standard
# error of the difference of the two rows' means (sample std, ddof 1, over each row's
# seeds), and one normalised point, below which a gap means nothing on these scores.
GAP_SE = 2.0
GAP_FLOOR = 1.0


def head_to_head_cell(mine: np.ndarray, other: np.ndarray, need: int,
                      other_need: int) -> str:
    """``mine`` against ``other`` (each row's per-seed last-50k means, ``(S,)``): the gap of
    their means, ``± margin`` (``GAP_SE`` standard errors of it) and ``wins``, ``ties`` or
    ``loses``; ``pending`` while either row has fewer seeds with a score than the queue
    gives it (``need``, ``other_need``)."""
    a, b = (np.asarray(v, float) for v in (mine, other))
    a, b = a[np.isfinite(a)], b[np.isfinite(b)]
    if not (a.size and b.size):
        return "no score (every seed of one side diverged)"
    gap = float(a.mean() - b.mean())
    if a.size < need or b.size < other_need:
        short = (f"{a.size} of {need} seeds" if a.size < need
                 else f"its {b.size} of {other_need} seeds")
        return f"{gap:+.1f}: pending ({short})"
    se = math.sqrt(sum(float(np.var(v, ddof=1)) / v.size if v.size > 1 else 0.0
                       for v in (a, b)))
    margin = max(GAP_SE * se, GAP_FLOOR)
    state = "wins" if gap > margin else "loses" if gap < -margin else "ties"
    return f"{gap:+.1f} ± {GAP_SE * se:.1f}: {state}"


def campaign_head_to_head(sets: OrderedDict[str, list[Run]]) -> str:
    """The recommended row (``VERDICT_ROW``) against every other row, one line per row,
    one column per set where it has runs; empty when it has none."""
    cols = [name for name, runs in sets.items() if any(r.row == VERDICT_ROW for r in runs)]
    others = sorted({r.row or "?" for name in cols for r in sets[name]} - {VERDICT_ROW})
    if not cols or not others:
        return ""
    by_set = {name: {r.row: r for r in sets[name]} for name in cols}
    lines = ["| row | " + " | ".join(cols) + " |", "| --- |" + " ---: |" * len(cols)]
    for row in others:
        cells = []
        for name in cols:
            mine, other = by_set[name][VERDICT_ROW], by_set[name].get(row)
            cells.append("" if other is None else head_to_head_cell(
                window_scores(mine), window_scores(other),
                _seeds_needed(VERDICT_ROW, name, mine), _seeds_needed(row, name, other)))
        lines.append(f"| {row} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def campaign_markdown(runs: list[Run]) -> list[str]:
    """The campaign's section of ``results.md``: an overview, then one section per set."""
    sets = campaign_sets(runs)
    facts = {name: _set_facts(mine) for name, mine in sets.items()}
    out = ["## Campaign: every row on every set", "",
           "Score: per seed, the mean normalised score of its evaluations in the last 50k "
           "steps (ten at one every 5k); then mean ± std (ddof 0) over the seeds (n = seeds "
           "run). The final and the best evaluation stand beside it in each set's table, "
           "with the critic's health (DESIGN §6: 0 < Q <= r_max/(1-γ) at every record, "
           "|Q(end)/Q(end-50k)| "
           "<= 1.5 and Q within x1/1.5..x1.5 of its 50k-before-the-end value at every "
           "record after it, critic loss not rising, |Δ ln α| < 1 over the last 50k). "
           "*data*: the "
           "behaviour policy's own level on that file (a mixed set's best part).", "",
           campaign_overview(sets, facts), "",
           f"{sum(r.seeds.size for rs in sets.values() for r in rs)} seed-runs, "
           f"{sum(wall_hours(r) for rs in sets.values() for r in rs):.1f} h of process wall "
           "time in all (each set's `wall (h)`: its seeds' processes, summed, evaluations "
           "and compiles included; runs on the two cores overlap in time).", ""]
    verdict = campaign_verdict(sets, facts)
    if verdict:
        out += [f"### The recommended setting (`{VERDICT_ROW}`) against its bars", "",
                "Per set, its score against each bar's (the last-50k means above, over "
                "seeds): `>` above, `>=` at least. A comparison is judged once both rows "
                "have every seed the queue gives them (three on a mixed set, two "
                "elsewhere; `seeds`: this row's), *pending* until then; the critic's "
                "health must hold for every seed.", "", verdict, ""]
    head_to_head = campaign_head_to_head(sets)
    if head_to_head:
        out += [f"### The recommended setting (`{VERDICT_ROW}`) against every row", "",
                f"Per set, `{VERDICT_ROW}`'s score minus the row's (the last-50k means "
                f"above), ± {GAP_SE:g} standard errors of that gap (sample std over each "
                "row's seeds): *wins* or *loses* beyond that margin and beyond "
                f"{GAP_FLOOR:g} point, *ties* within; *pending* until both rows have every "
                "seed the queue gives them. A row of a reduced budget (its set's table "
                "says so) is compared at that budget.", "", head_to_head, ""]
    for name, mine in sets.items():
        f = facts[name]
        out += [f"### {name}: `{f.file}`, `--env={f.env}`, evaluated in {f.gym_id}", "",
                data_level_text(f.level), "", campaign_set_table(mine), ""]
    return out


def results_markdown(runs: list[Run], env_table: bool) -> str:
    """The whole ``results.md``: campaign runs (merged ``seed<i>`` folders) per set, the
    others as Table 2, then every run."""
    campaign = [r for r in runs if r.set_name]
    others = [r for r in runs if not r.set_name]
    table2 = [] if not others else [
        "## Table 2", "", table2_grid(others) if env_table else table2_rows(others), "",
        *averages(others), ""]
    paper = (" `paper (D4RL)`: the paper's Table 2 \"OURS\" (3M steps, 4 seeds), shown "
             "only for runs on D4RL's own data (`data` = d4rl).") if others else ""
    return "\n".join([
        "# Results", "",
        "Outside the campaign's section: normalised score at each run's final evaluation, "
        "mean ± std (population, ddof 0) over the seeds that did not diverge; `seeds` = "
        "those / all; `diverged` where none is left." + paper, "",
        *(campaign_markdown(campaign) if campaign else []),
        *table2,
        "## Per run", "",
        "Diagnostics at the final evaluation over the live seeds: Q spreads (std across "
        "heads) on dataset actions and on policy actions, and their gap, averaged; max abs "
        "Q, the worst seed's.", "",
        per_run_table(runs), ""])
