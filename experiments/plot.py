"""Learning curves and results tables from ``experiments.train`` run folders.

    python -m experiments.plot runs/hopper-medium-mimo-K10-s0 runs/walker2d-... [--out=DIR]
    python -m experiments.plot runs/* --env-table

Each RUN_DIR holds ``config.json`` and ``metrics.jsonl`` (one record per evaluation per
seed), or ``K<k>/`` sub-folders that do (``--sweep_K`` runs); one ``metrics.jsonl`` may
hold several runs (``--sweep_beta`` and the other vmapped sweeps name them in ``run``).
Writes into ``--out`` (default: the first RUN_DIR):

* ``learning_curves.png``: normalised score against gradient steps, mean +- std over
  seeds, one line per (folder, run), one panel per dataset, the paper's final score
  dotted;
* ``results.md``: the final evaluation in the layout of the paper's Table 2 with the
  paper's "OURS" numbers beside ours (``--env_table``: rows env, a pair of columns per
  dataset, as in the paper; default: one row per env x dataset), then a per-run table
  with diverged seeds and the uncertainty diagnostics at the final evaluation.

Diverged seeds have NaN scores; they are left out of means and counted separately. A
RUN_DIR without metrics is reported in one line, exit status 2.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import sys
from collections import OrderedDict
from pathlib import Path

import numpy as np
from absl import app, flags

FLAGS = flags.FLAGS


def define_flags() -> None:
    """The command line's flags. Defined when run as a script, not on import: the loaders
    and tables below are imported by tests and notebooks next to ``experiments.train``,
    whose ``--out`` would otherwise clash with this one (absl DuplicateFlagError)."""
    flags.DEFINE_string("out", None, "folder for learning_curves.png and results.md "
                        "(default: the first RUN_DIR)")
    flags.DEFINE_bool("env_table", False, "Table 2 as in the paper: rows env, columns "
                      "dataset (ours and paper side by side); default one row per env x "
                      "dataset. Also spelled --env-table")

ENV_ORDER = ("halfcheetah", "hopper", "walker2d")
DATASET_ORDER = ("random", "medium", "medium-replay", "medium-expert", "expert")

# Paper Table 2, "OURS" (3M steps, 4 seeds); DESIGN.md section 5.
PAPER_TABLE2: dict[str, dict[str, float]] = {
    "halfcheetah": {"random": 31.5, "medium": 68.6, "medium-replay": 59.9,
                    "medium-expert": 100.9, "expert": 105.4},
    "hopper": {"random": 31.3, "medium": 93.2, "medium-replay": 102.9,
               "medium-expert": 111.6, "expert": 107.8},
    "walker2d": {"random": 21.3, "medium": 92.2, "medium-replay": 100.6,
                 "medium-expert": 112.9, "expert": 112.7},
}

# (metrics key, column title, how seeds are combined): spreads are averaged over the live
# seeds; |Q| max takes the worst live seed, since it is read as "how close to diverging".
DIAGNOSTICS: tuple[tuple[str, str, str], ...] = (
    ("diag/q_data_spread", "Q spread (data)", "mean"),
    ("diag/q_pi_spread", "Q spread (pi)", "mean"),
    ("diag/ood_spread_gap", "OOD gap", "mean"),
    ("train/q_abs_max", "max abs Q", "max"),
)


class PlotError(Exception):
    """A run folder that cannot be read: reported in one line, exit status 2."""


@dataclasses.dataclass
class Run:
    """One (folder, run name): its evaluation history.

    Attributes:
      folder: the folder holding ``metrics.jsonl``.
      label: how the folder is named in plots and tables (``RUN_DIR`` or ``RUN_DIR/K5``).
      run: the ``run`` field of its records (``default`` or e.g. ``beta=0.1``).
      env_name: ``<env>-<dataset>`` from ``config.json`` (``unknown`` without one).
      steps: ``(T,)`` evaluation steps, ascending.
      seeds: ``(S,)`` seed indices.
      scores: ``(T, S)`` normalised scores; NaN for diverged or missing seeds.
      final: the records of the last evaluation step, by seed index.
    """

    folder: Path
    label: str
    run: str
    env_name: str
    steps: np.ndarray
    seeds: np.ndarray
    scores: np.ndarray
    final: dict[int, dict]

    @property
    def env(self) -> str:
        return split_env_name(self.env_name)[0]

    @property
    def dataset(self) -> str:
        return split_env_name(self.env_name)[1]

    @property
    def name(self) -> str:
        """``label`` plus the run name where it is not ``default``."""
        return self.label if self.run == "default" else f"{self.label} [{self.run}]"

    @property
    def final_scores(self) -> np.ndarray:
        """``(S,)`` scores at the last evaluation, NaN for diverged seeds."""
        return self.scores[-1]

    @property
    def diverged_seeds(self) -> list[tuple[int, int]]:
        """``(seed index, step it diverged at)`` for seeds marked diverged at the end."""
        return [(s, int(r.get("diverged_step", -1))) for s, r in sorted(self.final.items())
                if r.get("diverged")]


def split_env_name(name: str) -> tuple[str, str]:
    """``"hopper-medium-replay"`` -> ``("hopper", "medium-replay")``; unknown: ``(name, "")``."""
    for env in ENV_ORDER:
        if name.startswith(env + "-"):
            return env, name[len(env) + 1:]
    return name, ""


def finite_mean_std(x: np.ndarray) -> tuple[float, float, int]:
    """Mean and population std (ddof 0, as ``train_loop``) of the finite entries, and
    their count; NaN, NaN, 0 when there are none."""
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if not x.size:
        return math.nan, math.nan, 0
    return float(np.mean(x)), float(np.std(x)), int(x.size)


def metric_folders(run_dir: Path) -> list[Path]:
    """The folders under ``run_dir`` holding ``metrics.jsonl``: itself, then ``K<k>/``
    sub-folders in increasing k. Raises PlotError when there are none."""
    if not run_dir.is_dir():
        raise PlotError(f"{run_dir}: no such run folder")
    found = [run_dir] if (run_dir / "metrics.jsonl").is_file() else []
    subs = [p for p in run_dir.iterdir()
            if p.is_dir() and re.fullmatch(r"K\d+", p.name) and (p / "metrics.jsonl").is_file()]
    found += sorted(subs, key=lambda p: int(p.name[1:]))
    if not found:
        raise PlotError(f"{run_dir}: no metrics.jsonl (nor K<k>/metrics.jsonl) in this folder")
    return found


def read_records(path: Path) -> list[dict]:
    """The records of one ``metrics.jsonl``; a line cut short by a kill is skipped."""
    records = []
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(rec, dict) and "step" in rec:
            records.append(rec)
    return records


def _score(rec: dict) -> float:
    value = rec.get("normalized_score")
    try:
        return math.nan if value is None else float(value)
    except (TypeError, ValueError):
        return math.nan


def load_folder(folder: Path, label: str) -> list[Run]:
    """Every run named in ``folder/metrics.jsonl``, in order of first appearance."""
    records = read_records(folder / "metrics.jsonl")
    if not records:
        raise PlotError(f"{folder}: metrics.jsonl holds no evaluation records")
    env_name = "unknown"
    config_path = folder / "config.json"
    if config_path.is_file():
        try:
            env_name = str(json.loads(config_path.read_text()).get("env") or "unknown")
        except (json.JSONDecodeError, AttributeError):
            print(f"warning: {config_path}: unreadable, env unknown", file=sys.stderr)
    by_run: OrderedDict[str, list[dict]] = OrderedDict()
    for rec in records:
        by_run.setdefault(str(rec.get("run", "default")), []).append(rec)
    runs = []
    for name, recs in by_run.items():
        steps = np.array(sorted({int(r["step"]) for r in recs}))
        seeds = np.array(sorted({int(r.get("seed_index", 0)) for r in recs}))
        t_of = {s: i for i, s in enumerate(steps)}
        s_of = {s: i for i, s in enumerate(seeds)}
        scores = np.full((steps.size, seeds.size), np.nan)
        final: dict[int, dict] = {}
        for r in recs:
            step, seed = int(r["step"]), int(r.get("seed_index", 0))
            scores[t_of[step], s_of[seed]] = _score(r)
            if step == steps[-1]:
                final[seed] = r
        runs.append(Run(folder, label, name, env_name, steps, seeds, scores, final))
    return runs


def load_runs(run_dirs: list[str]) -> list[Run]:
    """All runs of all RUN_DIRs (``K<k>`` sub-folders labelled ``RUN_DIR/K<k>``)."""
    runs = []
    for arg in run_dirs:
        base = Path(arg)
        for folder in metric_folders(base):
            label = arg.rstrip("/") if folder == base else f"{arg.rstrip('/')}/{folder.name}"
            runs.extend(load_folder(folder, label))
    return runs


def _order_key(env_name: str) -> tuple:
    env, dataset = split_env_name(env_name)
    return (ENV_ORDER.index(env) if env in ENV_ORDER else len(ENV_ORDER),
            DATASET_ORDER.index(dataset) if dataset in DATASET_ORDER else len(DATASET_ORDER),
            env_name)


def paper_score(env: str, dataset: str) -> float | None:
    return PAPER_TABLE2.get(env, {}).get(dataset)


# --------------------------------------------------------------------------- plot


def short_labels(runs: list[Run]) -> dict[int, str]:
    """Run names without the folders' common parent (``a/b/run1``, ``a/b/run2`` ->
    ``run1``, ``run2``), keyed by ``id(run)``."""
    parts = [Path(r.label).parts for r in runs]
    common = 0
    while (all(len(p) > common + 1 for p in parts)
           and len({p[common] for p in parts}) == 1):
        common += 1
    names = {}
    for r, p in zip(runs, parts):
        name = "/".join(p[common:])
        names[id(r)] = name if r.run == "default" else f"{name} [{r.run}]"
    return names


def plot_learning_curves(runs: list[Run], path: Path) -> None:
    """One panel per ``<env>-<dataset>``; each run's mean +- std over seeds against steps."""
    import matplotlib
    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    panels = sorted({r.env_name for r in runs}, key=_order_key)
    short = short_labels(runs)
    ncols = min(3, len(panels))
    nrows = math.ceil(len(panels) / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(5.2 * ncols, 4.6 * nrows), squeeze=False,
                             layout="constrained")  # makes room for legends below panels
    for ax, panel in zip(axes.flat, panels):
        for i, run in enumerate(r for r in runs if r.env_name == panel):
            color = plt.cm.tab10(i % 10)
            finite = np.isfinite(run.scores)
            n = finite.sum(axis=1)
            # Means over the finite seeds of each evaluation; NaN (a gap) where none is.
            total = np.where(finite, run.scores, 0.0).sum(axis=1)
            mean = np.where(n > 0, total / np.maximum(n, 1), np.nan)
            sq = np.where(finite, (run.scores - mean[:, None]) ** 2, 0.0).sum(axis=1)
            std = np.where(n > 0, np.sqrt(sq / np.maximum(n, 1)), np.nan)
            label = short[id(run)] + f" (n={run.seeds.size})"
            if run.diverged_seeds:
                label += f", {len(run.diverged_seeds)} diverged"
            ax.plot(run.steps, mean, color=color, lw=1.8, marker="o", ms=3, label=label)
            ax.fill_between(run.steps, mean - std, mean + std, color=color, alpha=0.18, lw=0)
        env, dataset = split_env_name(panel)
        paper = paper_score(env, dataset)
        if paper is not None:
            ax.axhline(paper, color="0.3", ls=":", lw=1.2, label=f"paper (OURS, 3M steps) {paper}")
        ax.set_title(panel)
        ax.set_xlabel("gradient steps")
        ax.set_ylabel("normalised score")
        ax.grid(alpha=0.3)
        # Below the panel: long run names would otherwise hide the curves.
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.25), ncol=1,
                  frameon=False)
    for ax in list(axes.flat)[len(panels):]:
        ax.set_visible(False)
    fig.suptitle("normalised score, mean ± std over seeds (diverged seeds left out)",
                 fontsize=10)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


# --------------------------------------------------------------------------- tables


def _fmt_score(mean: float, std: float) -> str:
    return "—" if math.isnan(mean) else f"{mean:.1f} ± {std:.1f}"


def _fmt_paper(value: float | None) -> str:
    return "—" if value is None else f"{value:.1f}"


def _variants(runs: list[Run]) -> dict[int, str]:
    """The name of each run as a Table 2 variant: its run name, tagged with a ``K<k>``
    sub-folder; the full folder name where that would not tell two runs apart."""
    def short(r: Run) -> str:
        tag = r.folder.name if re.fullmatch(r"K\d+", r.folder.name) and r.label.endswith(
            "/" + r.folder.name) else ""
        parts = [p for p in (tag, "" if r.run == "default" else r.run) if p]
        return " ".join(parts) or "ours"

    cells = [(r.env_name, short(r)) for r in runs]
    clash = len(set(cells)) < len(cells)
    return {id(r): (r.name if clash else short(r)) for r in runs}


def _seeds_cell(n_finite: int, run: Run) -> str:
    return f"{n_finite}/{run.seeds.size}"


def table2_rows(runs: list[Run]) -> str:
    """Table 2 as one row per env x dataset (x variant)."""
    variants = _variants(runs)
    lines = ["| env | dataset | run | step | ours | seeds | paper |",
             "| --- | --- | --- | ---: | ---: | ---: | ---: |"]
    for r in sorted(runs, key=lambda r: _order_key(r.env_name)):
        mean, std, n = finite_mean_std(r.final_scores)
        lines.append(f"| {r.env} | {r.dataset or '—'} | {variants[id(r)]} | "
                     f"{int(r.steps[-1])} | {_fmt_score(mean, std)} | {_seeds_cell(n, r)} | "
                     f"{_fmt_paper(paper_score(r.env, r.dataset))} |")
    return "\n".join(lines)


def table2_grid(runs: list[Run]) -> str:
    """Table 2 as in the paper: rows env (x variant), an (ours, paper) column pair per
    dataset; only the datasets some run covers."""
    variants = _variants(runs)
    datasets = [d for d in DATASET_ORDER if any(r.dataset == d for r in runs)]
    datasets += sorted({r.dataset for r in runs} - set(datasets))
    header = "| env | " + " | ".join(f"{d or '?'} (ours) | {d or '?'} (paper)"
                                     for d in datasets) + " |"
    lines = [header, "| --- |" + " ---: | ---: |" * len(datasets)]
    rows: OrderedDict[tuple[str, str], dict[str, Run]] = OrderedDict()
    # Stable sort on env only: variants keep the order they were given in (K5 before K10).
    for r in sorted(runs, key=lambda r: _order_key(r.env_name)[0]):
        rows.setdefault((r.env, variants[id(r)]), {})[r.dataset] = r
    multi = len({v for _, v in rows}) > 1
    for (env, variant), cells in rows.items():
        name = f"{env} ({variant})" if multi else env
        parts = []
        for d in datasets:
            run = cells.get(d)
            ours = _fmt_score(*finite_mean_std(run.final_scores)[:2]) if run else ""
            paper = _fmt_paper(paper_score(env, d))
            parts.append(f"{ours} | {paper}")
        lines.append(f"| {name} | " + " | ".join(parts) + " |")
    return "\n".join(lines)


def averages(runs: list[Run]) -> list[str]:
    """Per variant: our mean over the datasets it covers, and the paper's over the same."""
    variants = _variants(runs)
    out = []
    for variant in dict.fromkeys(variants[id(r)] for r in runs):
        ours, paper = [], []
        for r in runs:
            mean = finite_mean_std(r.final_scores)[0]
            p = paper_score(r.env, r.dataset)
            if variants[id(r)] == variant and not math.isnan(mean) and p is not None:
                ours.append(mean)
                paper.append(p)
        if ours:
            out.append(f"- {variant}: ours {np.mean(ours):.1f}, paper {np.mean(paper):.1f} "
                       f"({len(ours)} dataset(s))")
    if out:
        out.insert(0, "Average over the datasets each run covers, paper's on the same ones "
                      "(its average over all 15 is 83.6):")
        out.insert(1, "")
    return out


def _combine(values: list[float], how: str) -> float:
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if not v.size:
        return math.nan
    return float(np.max(v) if how == "max" else np.mean(v))


def per_run_table(runs: list[Run]) -> str:
    """Every run: final score, per-seed scores, diverged seeds, diagnostics."""
    head = ["folder", "run", "dataset", "step", "score", "seeds", "per seed", "diverged"]
    head += [title for _, title, _ in DIAGNOSTICS]
    lines = ["| " + " | ".join(head) + " |",
             "| --- | --- | --- | ---: | ---: | ---: | --- | --- |" + " ---: |" * len(DIAGNOSTICS)]
    for r in runs:
        mean, std, n = finite_mean_std(r.final_scores)
        diverged = dict(r.diverged_seeds)
        per_seed = ", ".join("div" if int(s) in diverged else
                             ("—" if not math.isfinite(x) else f"{x:.1f}")
                             for s, x in zip(r.seeds, r.final_scores))
        div = ", ".join(f"seed {s} at {step}" if step >= 0 else f"seed {s}"
                        for s, step in diverged.items()) or "none"
        live = [rec for s, rec in r.final.items() if s not in diverged]
        diag = []
        for key, _, how in DIAGNOSTICS:
            value = _combine([rec.get(key, math.nan) for rec in live], how)
            diag.append("—" if math.isnan(value) else f"{value:.3g}")
        lines.append(f"| {r.label} | {r.run} | {r.env_name} | {int(r.steps[-1])} | "
                     f"{_fmt_score(mean, std)} | {_seeds_cell(n, r)} | {per_seed} | {div} | "
                     + " | ".join(diag) + " |")
    return "\n".join(lines)


def results_markdown(runs: list[Run], env_table: bool) -> str:
    """The whole ``results.md``."""
    parts = [
        "# MIMO-Q results",
        "",
        "Normalised D4RL score at each run's final evaluation: mean ± std (population, "
        "ddof 0) over the seeds that did not diverge; `seeds` = those / all. Paper: "
        "Table 2, \"OURS\" (3M steps, 4 seeds).",
        "",
        "## Table 2",
        "",
        table2_grid(runs) if env_table else table2_rows(runs),
        "",
        *averages(runs),
        "",
        "## Per run",
        "",
        "Diagnostics at the final evaluation over the live seeds: Q spreads (std across "
        "heads) on dataset actions and on policy actions, and their gap, averaged; max "
        "abs Q, the worst seed's.",
        "",
        per_run_table(runs),
        "",
    ]
    return "\n".join(parts)


# --------------------------------------------------------------------------- main


def _accept_dashes(argv: list[str]) -> list[str]:
    """``--env-table`` / ``--noenv-table`` as spellings of the absl flag ``env_table``."""
    out = []
    for a in argv:
        for dashed, flag in (("--env-table", "--env_table"), ("--noenv-table", "--noenv_table")):
            if a == dashed or a.startswith(dashed + "="):
                a = flag + a[len(dashed):]
        out.append(a)
    return out


def main(argv: list[str]) -> None:
    run_dirs = argv[1:]
    try:
        if not run_dirs:
            raise PlotError("give at least one RUN_DIR")
        runs = load_runs(run_dirs)
        out = Path(FLAGS.out or run_dirs[0])
        out.mkdir(parents=True, exist_ok=True)
        plot_learning_curves(runs, out / "learning_curves.png")
        markdown = results_markdown(runs, FLAGS.env_table)
        (out / "results.md").write_text(markdown)
    except (PlotError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    print(markdown)
    print(f"wrote {out / 'learning_curves.png'} and {out / 'results.md'}")


if __name__ == "__main__":
    define_flags()
    app.run(main, argv=_accept_dashes(sys.argv))
