"""Learning curves, training curves and results tables from ``experiments.train`` run
folders.

    python -m experiments.plot runs/hopper-medium-d4rl-mimoq-K10-s0 runs/... [--out=DIR]
    python -m experiments.plot runs/* --env-table
    python -m experiments.plot results/campaign --out=docs/campaign

Each RUN_DIR holds ``config.json``, ``metrics.jsonl`` (evaluations) and ``train.jsonl``
(training records), or ``K<k>/`` sub-folders that do (``--sweep_K``), or is a root with run
folders somewhere below it. Folders ``<row>/<set>/seed<i>`` (the results campaign's) are
one run per row and set, seeds ``i``. Writes into ``--out`` (default: the first RUN_DIR):

* ``learning_curves.png``: normalised score against gradient steps, mean ± std over seeds,
  one line per algorithm x sweep point x folder, one panel per dataset; the paper's final
  D4RL score dotted where the data is D4RL's. Campaign runs: one panel per set (its file
  and ``--env``), one line per row, the data's own level dashed (a mixed set's best
  part's);
* ``training_curves.png``: critic loss, Q, alpha and the Q spread across heads against
  steps, from the training records (campaign runs: one line of panels per set); a
  symmetric-log axis where one curve spans orders of magnitude more than the rest;
* ``scores.png`` (campaign runs only): the table's scores drawn, per set each row's
  seeds (their last-50k means) and mean ± std, best first, beside the data's level;
* ``results.md``: Table-2-style results with algorithms side by side (campaign runs: per
  set, beside the data's own level), then every run with its diverged seeds and
  diagnostics (``experiments.results``).

A record line that cannot be read (cut short by a kill, corrupted) is skipped with a
warning naming its file and line.
"""

from __future__ import annotations

import math
import sys
import warnings
from pathlib import Path

import numpy as np
from absl import app, flags

from experiments.cli import (check_output_file, parse_flags_one_line, quiet_library_logs,
                             run_reporting)
from experiments.results import (campaign_sets, mean_std_over_seeds, merge_seed_folders,
                                 order_key, paper, results_markdown, window_scores)
from mimoq_jax import records
from mimoq_jax.data.levels import run_data_level
from mimoq_jax.errors import UserError
from mimoq_jax.records import Run, load_runs, run_config

FLAGS = flags.FLAGS

# Training-record curves: (record key, panel title).
TRAINING_PANELS = (("train/critic_loss", "critic loss"), ("train/q_mean", "mean Q"),
                   ("train/alpha", "alpha"), ("diag/q_data_spread", "Q spread (data)"))


def define_flags() -> None:
    """Defined when run as a program, not on import: ``experiments.train`` imports the
    figure functions and has an ``--out`` of its own."""
    flags.DEFINE_string("out", None, "folder for the figures and results.md (default: the "
                        "first RUN_DIR)")
    flags.DEFINE_bool("env_table", False, "Table 2 as in the paper: rows env, columns "
                      "dataset; default one row per env x dataset. Also --env-table")


def short_labels(runs: list[Run]) -> dict[int, str]:
    """Curve labels: algorithm, folder without the common parent, sweep point."""
    parts = [Path(r.label).parts for r in runs]
    common = 0
    while all(len(p) > common + 1 for p in parts) and len({p[common] for p in parts}) == 1:
        common += 1
    names = {}
    for r, p in zip(runs, parts):
        name = f"{r.algo} {'/'.join(p[common:])}"
        names[id(r)] = name if r.run == "default" else f"{name} [{r.run}]"
    return names


def curve_label(run: Run, short: dict[int, str]) -> str:
    """A curve's name: the campaign row, else the short label (``short_labels``)."""
    return run.row or short[id(run)]


def curve_colours(runs: list[Run], short: dict[int, str]) -> dict[str, tuple]:
    """One colour per curve name across every panel, so a row reads the same on every
    set: tab10 while there are at most ten names, tab20 beyond."""
    import matplotlib
    names = sorted({curve_label(r, short) for r in runs})
    cmap = matplotlib.colormaps["tab10" if len(names) <= 10 else "tab20"]
    return {name: cmap(i % cmap.N) for i, name in enumerate(names)}


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt
    return plt


def _figure(panels: int):
    plt = _pyplot()
    ncols = min(3, panels)
    fig, axes = plt.subplots(math.ceil(panels / ncols), ncols, squeeze=False,
                             figsize=(5.2 * ncols, 4.6 * math.ceil(panels / ncols)),
                             layout="constrained")
    return plt, fig, axes


def _band(ax, x, values, color, label) -> None:
    mean, std = mean_std_over_seeds(values)
    ax.plot(x, mean, color=color, lw=1.8, marker="o", ms=3, label=label)
    ax.fill_between(x, mean - std, mean + std, color=color, alpha=0.18, lw=0)


def panel_of(run: Run) -> str:
    """A run's panel: its set for a campaign run, else its ``<env>-<dataset>``."""
    return f"set:{run.set_name}" if run.set_name else run.env_name


def panel_title(run: Run) -> str:
    """A campaign set's panel names its data file and ``--env`` kind."""
    if not run.set_name:
        return run.env_name
    path = run_config(run.folder).get("identity", {}).get("data", {}).get("path")
    return f"{Path(path).name if path else run.set_name} (--env={run.env_name})"


def data_references(runs: list[Run]) -> dict[str, tuple[str, float]]:
    """Per campaign panel, the data's line to beat (see ``DataLevel.reference``)."""
    refs = {}
    for run in runs:
        key = panel_of(run)
        if run.set_name and key not in refs:
            level = run_data_level(run.folder)
            if level is not None and level.reference is not None:
                refs[key] = level.reference
    return refs


def plot_learning_curves(runs: list[Run], path: Path,
                         references: dict[str, float] | None = None) -> None:
    """One panel per ``<env>-<dataset>`` (per set for campaign runs); each run's mean ± std
    over seeds against steps; ``references`` (label -> score) drawn as dashed lines in every
    panel, a campaign set's data level in its own."""
    quiet_library_logs()
    first = {}
    for r in runs:
        first.setdefault(panel_of(r), r)
    panels = sorted(first, key=lambda p: (order_key(first[p].env_name), p))
    own = data_references(runs)
    plt, fig, axes = _figure(len(panels))
    short = short_labels(runs)
    colours = curve_colours(runs, short)
    for ax, panel in zip(axes.flat, panels):
        mine = [r for r in runs if panel_of(r) == panel]
        mine.sort(key=lambda r: r.row or "")
        for run in mine:
            name = curve_label(run, short)
            label = name + f" (n={run.seeds.size})"
            if run.diverged_seeds:
                label += f", {len(run.diverged_seeds)} diverged"
            _band(ax, run.steps, run.scores, colours[name], label)
        theirs = next((paper(r) for r in mine if paper(r) is not None), None)
        if theirs is not None:
            ax.axhline(theirs, color="0.3", ls=":", lw=1.2,
                       label=f"paper, D4RL (3M steps) {theirs}")
        lines = dict(references or {})
        if panel in own:
            lines[own[panel][0]] = own[panel][1]
        for j, (name, value) in enumerate(lines.items()):
            ax.axhline(value, color=plt.cm.Dark2(j % 8), ls="--", lw=1.0,
                       label=f"{name} {value:.1f}")
        ax.set(title=panel_title(first[panel]), xlabel="gradient steps",
               ylabel="normalised score")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.25), frameon=False)
    for ax in list(axes.flat)[len(panels):]:
        ax.set_visible(False)
    fig.suptitle("normalised score, mean ± std over seeds (diverged seeds left out)",
                 fontsize=10)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def training_series(run: Run, key: str) -> tuple[np.ndarray, np.ndarray]:
    """``(steps (T,), values (T, S))`` of one training-record key (a vector value, e.g. per
    head, is averaged); NaN where a seed has no record or had diverged."""
    steps = np.array(sorted({int(r["step"]) for r in run.train}))
    values = np.full((steps.size, run.seeds.size), np.nan)
    t_of = {s: i for i, s in enumerate(steps)}
    s_of = {int(s): i for i, s in enumerate(run.seeds)}
    for r in run.train:
        v, seed = r.get(key), int(r.get("seed_index", 0))
        if v is not None and seed in s_of and not r.get("diverged"):
            values[t_of[int(r["step"])], s_of[seed]] = float(np.mean(v))
    return steps, values


def wide_scale(ax, values: np.ndarray) -> None:
    """A symmetric-log y axis where one curve spans orders of magnitude more than the
    rest (a runaway critic's Q at 1e7 beside healthy ones at 100), which a linear axis
    would flatten into one line; linear otherwise."""
    finite = np.abs(values[np.isfinite(values)])
    typical = float(np.median(finite)) if finite.size else 0.0
    if typical > 0 and finite.max() / typical > 100:
        ax.set_yscale("symlog", linthresh=typical)


def _training_panel(ax, runs: list[Run], key: str, colour_of, label_of) -> None:
    drawn = []
    for run in runs:
        steps, values = training_series(run, key)
        if np.isfinite(values).any():
            _band(ax, steps, values, colour_of(run), label_of(run))
            drawn.append(values.ravel())
    wide_scale(ax, np.concatenate(drawn) if drawn else np.array([]))
    ax.set(xlabel="gradient steps")
    ax.grid(alpha=0.3)


def plot_training_curves(runs: list[Run], path: Path) -> bool:
    """Training records against steps, one panel per ``TRAINING_PANELS`` key (campaign
    runs: one line of such panels per set, a row's colour as in the learning curves);
    False (and nothing written) when no run has training records."""
    runs = [r for r in runs if r.train]
    if not runs:
        return False
    short = short_labels(runs)
    if all(r.set_name for r in runs):
        return _campaign_training_curves(runs, path, short)
    plt, fig, axes = _figure(len(TRAINING_PANELS))
    index = {id(r): i for i, r in enumerate(runs)}
    for ax, (key, title) in zip(axes.flat, TRAINING_PANELS):
        _training_panel(ax, runs, key, lambda r: plt.cm.tab10(index[id(r)] % 10),
                        lambda r: f"{short[id(r)]} {r.env_name}")
        ax.set(title=title)
    list(axes.flat)[0].legend(fontsize=7, loc="best")
    for ax in list(axes.flat)[len(TRAINING_PANELS):]:
        ax.set_visible(False)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return True


def _campaign_training_curves(runs: list[Run], path: Path, short: dict[int, str]) -> bool:
    plt = _pyplot()
    sets = campaign_sets(runs)
    colours = curve_colours(runs, short)
    cols = len(TRAINING_PANELS)
    fig, axes = plt.subplots(len(sets), cols, squeeze=False, layout="constrained",
                             figsize=(4.2 * cols + 1.6, 3.2 * len(sets)))
    for line, (set_name, mine) in zip(axes, sets.items()):
        mine = sorted(mine, key=lambda r: r.row or "")
        for ax, (key, title) in zip(line, TRAINING_PANELS):
            _training_panel(ax, mine, key, lambda r: colours[curve_label(r, short)],
                            lambda r: f"{curve_label(r, short)} (n={r.seeds.size})")
            ax.set_title(f"{set_name}: {title}", fontsize=9)
        # The fullest panel's names: a row without one key (TD3-BC has no alpha) is listed.
        handles, labels = max((ax.get_legend_handles_labels() for ax in line),
                              key=lambda hl: len(hl[0]))
        if handles:
            line[-1].legend(handles, labels, fontsize=7, loc="upper left",
                            bbox_to_anchor=(1.02, 1.0), frameon=False)
    fig.suptitle("training records, mean ± std over seeds (a symmetric-log axis where one "
                 "curve spans orders of magnitude more than the rest)", fontsize=10)
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)
    return True


def score_lines(runs: list[Run], short: dict[int, str]) -> list[tuple[str, str, np.ndarray]]:
    """One set's rows for the score figure, best mean first (rows with no score last):
    ``(tick label, curve name, per-seed last-50k means (S,))``. The tick names the seeds
    and, for a run shorter than the set's longest, the steps it reached."""
    most = max(r.last_step for r in runs)
    lines = []
    for run in runs:
        name = curve_label(run, short)
        step = run.last_step
        reached = f"{step // 1000}k" if step % 1000 == 0 else f"{step:,}"
        reduced = f" ({reached} steps)" if step < most else ""
        lines.append((f"{name}{reduced} n={run.seeds.size}", name, window_scores(run)))
    return sorted(lines, key=lambda line: (-np.nanmean(line[2]) if np.isfinite(line[2]).any()
                                           else math.inf, line[1]))


def plot_campaign_scores(runs: list[Run], path: Path) -> bool:
    """The campaign table drawn: one panel per set, one line per row, best score first:
    each seed's last-50k mean (``window_scores``) as a dot, the mean over seeds
    with its std as a bar, the data's line to beat dashed. A row run at a reduced budget
    says so in its name. False (nothing written) when no run is a campaign run."""
    runs = [r for r in runs if r.set_name]
    if not runs:
        return False
    plt = _pyplot()
    sets = campaign_sets(runs)
    short = short_labels(runs)
    colours = curve_colours(runs, short)
    own = data_references(runs)
    height = max(len(mine) for mine in sets.values())
    ncols = min(3, len(sets))
    nrows = math.ceil(len(sets) / ncols)
    fig, axes = plt.subplots(nrows, ncols, squeeze=False, layout="constrained",
                             figsize=(5.0 * ncols, (0.32 * height + 1.3) * nrows))
    for ax, mine in zip(axes.flat, sets.values()):
        lines = score_lines(mine, short)
        for y, (tick, name, per_seed) in enumerate(lines):
            finite = per_seed[np.isfinite(per_seed)]
            ax.scatter(finite, np.full(finite.size, y), s=14, color=colours[name], zorder=3)
            if finite.size:
                ax.errorbar(finite.mean(), y, xerr=finite.std(), fmt="|", ms=14, mew=2.5,
                            color=colours[name], capsize=3, zorder=2)
        ax.set_yticks(range(len(lines)), [tick for tick, _, _ in lines], fontsize=8)
        ax.set_ylim(len(lines) - 0.5, -0.5)
        key = panel_of(mine[0])
        if key in own:
            ax.axvline(own[key][1], color="0.35", ls="--", lw=1.0,
                       label=f"{own[key][0]} {own[key][1]:.1f}")
            ax.legend(fontsize=7, loc="lower right")
        ax.set(title=panel_title(mine[0]), xlabel="normalised score, last-50k mean")
        ax.title.set_fontsize(9)
        ax.grid(alpha=0.3, axis="x")
    for ax in list(axes.flat)[len(sets):]:
        ax.set_visible(False)
    fig.suptitle("score per row: dots = seeds (each its last-50k mean), bar = mean ± std "
                 "over seeds", fontsize=10)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return True


def _accept_dashes(argv: list[str]) -> list[str]:
    """``--env-table`` / ``--noenv-table`` as spellings of the absl flag ``env_table``."""
    out = []
    for a in argv:
        for dashed, flag in (("--env-table", "--env_table"), ("--noenv-table", "--noenv_table")):
            if a == dashed or a.startswith(dashed + "="):
                a = flag + a[len(dashed):]
        out.append(a)
    return out


def load_runs_warning(run_dirs: list[str]) -> list[Run]:
    """``load_runs`` (campaign seed folders merged), each record line it skipped reported
    as one ``warning:`` line on stderr: a silently dropped evaluation would bias a table."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", records.SkippedRecord)
        runs = merge_seed_folders(load_runs(run_dirs))
    for w in caught:
        if issubclass(w.category, records.SkippedRecord):
            print(f"warning: {w.message}", file=sys.stderr)
        else:  # not ours to swallow
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return runs


def main(argv: list[str]) -> None:
    def body() -> None:
        run_dirs = argv[1:]
        if not run_dirs:
            raise UserError("give at least one RUN_DIR")
        runs = load_runs_warning(run_dirs)
        out = Path(FLAGS.out or run_dirs[0])
        if out.exists() and not out.is_dir():
            raise UserError(f"--out {out}: is a file; name a folder")
        check_output_file("out", out / "results.md")
        plot_learning_curves(runs, out / "learning_curves.png")
        wrote = [out / "learning_curves.png"]
        if plot_training_curves(runs, out / "training_curves.png"):
            wrote.append(out / "training_curves.png")
        if plot_campaign_scores(runs, out / "scores.png"):
            wrote.append(out / "scores.png")
        markdown = results_markdown(runs, FLAGS.env_table)
        (out / "results.md").write_text(markdown)
        print(markdown)
        print(f"wrote {', '.join(map(str, wrote))} and {out / 'results.md'}")

    run_reporting(body, verbosity=FLAGS.verbosity)


if __name__ == "__main__":
    define_flags()
    app.run(main, argv=_accept_dashes(sys.argv), flags_parser=parse_flags_one_line)
