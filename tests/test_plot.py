"""Tests for experiments.plot on synthetic run folders written here."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from experiments import plot

ROOT = Path(__file__).resolve().parents[1]
STEPS = (1000, 2000, 3000)
RUNS = ({"beta": 0.0}, {"beta": 0.1})
SEEDS = 2


def write_run(folder: Path, env: str, rng: np.random.Generator, nan_seed: tuple[int, int]
              ) -> np.ndarray:
    """A ``--sweep_beta`` style folder: 2 runs x 2 seeds x 3 evals, in train_loop's format.

    Seed ``nan_seed = (run, seed)`` diverges at the second evaluation (NaN scores from
    then on). Returns the scores ``(runs, seeds, evals)`` that were written.
    """
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps(
        {"env": env, "seeds": SEEDS, "grid": list(RUNS), "steps": STEPS[-1]}))
    scores = rng.uniform(10, 90, (len(RUNS), SEEDS, len(STEPS)))
    scores[nan_seed[0], nan_seed[1], 1:] = np.nan
    with open(folder / "metrics.jsonl", "w") as f:
        for t, step in enumerate(STEPS):
            for g, hp in enumerate(RUNS):
                for s in range(SEEDS):
                    diverged = (g, s) == nan_seed and t >= 1
                    rec = {"step": step, "run": ",".join(f"{k}={v:g}" for k, v in hp.items()),
                           "hparams": hp, "seed_index": s, "row": g * SEEDS + s,
                           "return_mean": float(scores[g, s, t]) * 30,
                           "normalized_score": float(scores[g, s, t]),
                           "diverged": diverged, "diverged_step": STEPS[1] if diverged else -1,
                           "train/critic_loss": 1.0,
                           "train/q_abs_max": 1e12 if diverged else 100.0 + s,
                           "diag/q_data_spread": 0.5 + g, "diag/q_pi_spread": 0.8 + g,
                           "diag/ood_spread_gap": 0.3, "diag/q_data_max": 10.0}
                    f.write(json.dumps(rec) + "\n")  # json writes NaN as NaN, as train does
    return scores


def expected_cell(scores: np.ndarray) -> str:
    """``mean ± std`` of the finite final-eval scores, computed independently of plot."""
    final = scores[:, -1]
    final = final[~np.isnan(final)]
    return f"{np.mean(final):.1f} ± {np.std(final):.1f}"


@pytest.fixture()
def runs(tmp_path: Path) -> tuple[Path, Path, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    a, b = tmp_path / "hopper_run", tmp_path / "walker_sweep"
    sa = write_run(a, "hopper-medium", rng, nan_seed=(1, 0))
    # A --sweep_K layout: the runs sit in K<k> sub-folders.
    sb = write_run(b / "K5", "walker2d-medium-expert", rng, nan_seed=(0, 1))
    return a, b, sa, sb


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "experiments.plot", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)


def test_plot_cli_writes_figure_and_tables(runs, tmp_path: Path) -> None:
    a, b, sa, sb = runs
    out = tmp_path / "report"
    proc = run_cli(str(a), str(b), f"--out={out}")
    assert proc.returncode == 0, proc.stderr
    png = out / "learning_curves.png"
    assert png.is_file() and png.stat().st_size > 10_000
    md = (out / "results.md").read_text()
    # Ours (mean ± std over the non-diverged seeds) beside the paper's number.
    assert f"| hopper | medium | beta=0.1 | 3000 | {expected_cell(sa[1])} | 1/2 | 93.2 |" in md
    assert f"| hopper | medium | beta=0 | 3000 | {expected_cell(sa[0])} | 2/2 | 93.2 |" in md
    assert (f"| walker2d | medium-expert | K5 beta=0 | 3000 | {expected_cell(sb[0])} | 1/2 "
            f"| 112.9 |") in md
    # Per-run table: the diverged seed, and diagnostics of the live seeds only.
    assert "seed 0 at 2000" in md and "seed 1 at 2000" in md
    row = next(line for line in md.splitlines() if line.startswith(f"| {a} | beta=0.1 |"))
    assert row.rstrip(" |").endswith("1.5 | 1.8 | 0.3 | 101")  # q_abs_max of seed 1 only
    assert "nan" not in md.lower()


def test_env_table_layout(runs, tmp_path: Path) -> None:
    a, _, sa, _ = runs
    out = tmp_path / "grid"
    # The dashed spelling the README uses.
    proc = run_cli(str(a), f"--out={out}", "--env-table")
    assert proc.returncode == 0, proc.stderr
    md = (out / "results.md").read_text()
    assert "| env | medium (ours) | medium (paper) |" in md
    assert f"| hopper (beta=0.1) | {expected_cell(sa[1])} | 93.2 |" in md


def test_default_out_is_first_run_dir(runs) -> None:
    a, _, _, _ = runs
    proc = run_cli(str(a))
    assert proc.returncode == 0, proc.stderr
    assert (a / "learning_curves.png").is_file() and (a / "results.md").is_file()


@pytest.mark.parametrize("make", ["missing", "empty_dir"])
def test_missing_metrics_is_one_line_error(tmp_path: Path, make: str) -> None:
    folder = tmp_path / "no_run"
    if make == "empty_dir":
        folder.mkdir()
    proc = run_cli(str(folder))
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and str(folder) in lines[0], proc.stderr


def test_load_runs_nan_and_cut_line(runs) -> None:
    a, _, sa, _ = runs
    with open(a / "metrics.jsonl", "a") as f:
        f.write('{"step": 4000, "run": "be')  # a line cut short by a kill
    loaded = plot.load_runs([str(a)])
    assert [r.run for r in loaded] == ["beta=0", "beta=0.1"]
    r = loaded[1]
    assert r.scores.shape == (3, 2) and np.isnan(r.scores[1:, 0]).all()
    np.testing.assert_allclose(r.scores[:, 1], sa[1, 1])
    assert r.diverged_seeds == [(0, 2000)]
    mean, std, n = plot.finite_mean_std(r.final_scores)
    assert n == 1 and math.isclose(mean, sa[1, 1, -1]) and std == 0.0
