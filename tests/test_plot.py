"""Tests for experiments.plot on synthetic run folders written here."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from experiments import plot, results
from mimoq_jax import records
from mimoq_jax.data import levels

ROOT = Path(__file__).resolve().parents[1]
STEPS = (1000, 2000, 3000)
RUNS = ({"beta": 0.0}, {"beta": 0.1})
SEEDS = 2


def write_run(folder: Path, env: str, rng: np.random.Generator, nan_seed: tuple[int, int],
              source: str = "d4rl", algo: str = "mimoq") -> np.ndarray:
    """A ``--sweep_beta`` style folder: 2 runs x 2 seeds x 3 evals, in train_loop's format.

    Seed ``nan_seed = (run, seed)`` diverges at the second evaluation (NaN scores from
    then on). Returns the scores ``(runs, seeds, evals)`` that were written.
    """
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps(
        {"env": env, "source": source, "algo": algo, "identity": {"seeds": SEEDS,
         "grid": list(RUNS)}, "steps": STEPS[-1]}))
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
    with open(folder / "train.jsonl", "w") as f:
        for step in (500, *STEPS):
            for g, hp in enumerate(RUNS):
                for s in range(SEEDS):
                    f.write(json.dumps({"step": step, "run": ",".join(
                        f"{k}={v:g}" for k, v in hp.items()), "seed_index": s,
                        "row": g * SEEDS + s, "diverged": False, "wall_time": step / 100,
                        "updates_per_s": 100.0, "train/critic_loss": 1.0 / step,
                        "train/q_mean": step / 100, "train/alpha": 0.5,
                        "diag/q_data_spread": [0.1, 0.2]}) + "\n")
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
    sb = write_run(b / "K5", "walker2d-medium-expert", rng, nan_seed=(0, 1),
                   source="collected")
    return a, b, sa, sb


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "experiments.plot", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)


def test_plot_cli_writes_figures_and_tables(runs, tmp_path: Path) -> None:
    a, b, sa, sb = runs
    out = tmp_path / "report"
    proc = run_cli(str(a), str(b), f"--out={out}")
    assert proc.returncode == 0, proc.stderr
    for png in ("learning_curves.png", "training_curves.png"):
        assert (out / png).stat().st_size > 10_000
    md = (out / "results.md").read_text()
    assert md == results.results_markdown(records.load_runs([str(a), str(b)]), False)
    assert "Traceback" not in proc.stderr


def test_table2_rows_paper_column_only_for_d4rl_data(runs) -> None:
    a, b, sa, sb = runs
    md = results.results_markdown(records.load_runs([str(a), str(b)]), env_table=False)
    # Ours (mean ± std over the non-diverged seeds) beside the paper's D4RL number.
    assert (f"| hopper | medium | d4rl | mimoq beta=0.1 | 3000 | {expected_cell(sa[1])} | 1/2 "
            f"| 93.2 |") in md
    assert f"| hopper | medium | d4rl | mimoq beta=0 | 3000 | {expected_cell(sa[0])} | 2/2 |" in md
    # Data made here: no paper number beside it.
    assert (f"| walker2d | medium-expert | collected | mimoq K5 beta=0 | 3000 | "
            f"{expected_cell(sb[0])} | 1/2 | — |") in md
    assert "seed 0 at 2000" in md and "seed 1 at 2000" in md
    row = next(line for line in md.splitlines() if line.startswith(f"| {a} | mimoq | beta=0.1 |"))
    assert row.rstrip(" |").endswith("1.5 | 1.8 | 0.3 | 101")  # q_abs_max of seed 1 only
    assert "nan" not in md.lower()


def test_algorithms_side_by_side_and_a_diverged_setting_shown(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    ours, theirs = tmp_path / "mimoq_run", tmp_path / "edac_run"
    write_run(ours, "hopper-medium", rng, nan_seed=(0, 0))
    write_run(theirs, "hopper-medium", rng, nan_seed=(0, 0), algo="edac")
    # Every seed of edac's beta=0.1 diverges.
    lines = [json.loads(x) for x in (theirs / "metrics.jsonl").read_text().splitlines()]
    for r in lines:
        if r["run"] == "beta=0.1" and r["step"] == STEPS[-1]:
            r.update(normalized_score=math.nan, diverged=True, diverged_step=STEPS[-1])
    (theirs / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
    loaded = records.load_runs([str(ours), str(theirs)])
    md = results.table2_rows(loaded)
    assert "| mimoq beta=0.1 |" in md and "| edac beta=0.1 |" in md
    edac_row = next(x for x in md.splitlines() if "| edac beta=0.1 |" in x)
    assert "| diverged | 0/2 |" in edac_row
    grid = results.table2_grid(loaded)
    assert "| hopper (edac beta=0.1) | diverged | 93.2 |" in grid
    assert plot.short_labels(loaded)[id(loaded[0])].startswith("mimoq")


def test_env_table_layout(runs, tmp_path: Path) -> None:
    a, _, sa, _ = runs
    md = results.results_markdown(records.load_runs([str(a)]), env_table=True)
    assert "| env | medium (ours) | medium (paper, D4RL) |" in md
    assert f"| hopper (mimoq beta=0.1) | {expected_cell(sa[1])} | 93.2 |" in md


def test_training_series_from_train_records(runs) -> None:
    a, _, _, _ = runs
    run = records.load_runs([str(a)])[0]
    steps, values = plot.training_series(run, "diag/q_data_spread")
    assert steps.tolist() == [500, *STEPS] and values.shape == (4, SEEDS)
    np.testing.assert_allclose(values, 0.15)  # a per-head vector, averaged
    steps, values = plot.training_series(run, "train/critic_loss")
    np.testing.assert_allclose(values[:, 0], [1 / s for s in (500, *STEPS)])


@pytest.mark.parametrize("make", ["missing", "empty_dir", "out_is_file", "run_is_file"])
def test_bad_input_is_one_line_error(runs, tmp_path: Path, make: str, capsys) -> None:
    folder = tmp_path / "no_run"
    args = [str(folder)]
    if make == "empty_dir":
        folder.mkdir()
    if make == "run_is_file":  # e.g. metrics.jsonl named instead of its folder
        folder.write_text("{}\n")
    if make == "out_is_file":
        (tmp_path / "a_file").write_text("x")
        args = [str(runs[0]), f"--out={tmp_path / 'a_file'}"]
    with pytest.raises(SystemExit) as e:
        _run_in_process(args)
    assert e.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:"), lines
    assert ("a_file" if make == "out_is_file" else "no_run") in lines[0]
    if make == "run_is_file":
        assert "is a file, not a run folder" in lines[0]


def _run_in_process(args: list[str]) -> None:
    """``plot.main`` with its flags on a private FlagValues (``--out`` is also train's)."""
    from absl import flags
    values = flags.FlagValues()
    flags.DEFINE_string("out", None, "", flag_values=values)
    flags.DEFINE_bool("env_table", False, "", flag_values=values)
    flags.DEFINE_integer("verbosity", 0, "", flag_values=values)
    values(["plot", *[a for a in args if a.startswith("--")]])
    saved, plot.FLAGS = plot.FLAGS, values
    try:
        plot.main(["plot", *[a for a in args if not a.startswith("--")]])
    finally:
        plot.FLAGS = saved


def test_a_run_without_evaluations_is_read_as_one(runs, tmp_path: Path) -> None:
    """``--eval_episodes=0`` leaves training records only: a run with no evaluations."""
    a = runs[0]
    (a / "metrics.jsonl").unlink()
    loaded = records.load_runs([str(a)])
    assert [r.run for r in loaded] == ["beta=0", "beta=0.1"]
    r = loaded[0]
    assert r.steps.size == 0 and r.scores.shape == (0, SEEDS) and r.seeds.tolist() == [0, 1]
    assert r.last_step == STEPS[-1] and np.isnan(r.final_scores).all() and r.train
    assert "no evaluations" in results.table2_rows(loaded)
    _run_in_process([str(a), f"--out={tmp_path / 'figs'}"])
    assert "no evaluations" in (tmp_path / "figs" / "results.md").read_text()


@pytest.mark.parametrize("text", ['{"env": "hopper-medium", "identity": {', "[1, 2]"])
def test_a_corrupt_config_is_one_line_naming_it(runs, text: str, capsys) -> None:
    a = runs[0]
    (a / "config.json").write_text(text)
    with pytest.raises(SystemExit) as e:
        _run_in_process([str(a)])
    assert e.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {a / 'config.json'}: corrupt"), lines


def test_load_runs_nan_and_cut_line(runs) -> None:
    a, _, sa, _ = runs
    with open(a / "metrics.jsonl", "a") as f:
        f.write('{"step": 4000, "run": "be')  # a line cut short by a kill
    with pytest.warns(records.SkippedRecord, match=r"metrics\.jsonl:\d+: skipped"):
        loaded = records.load_runs([str(a)])  # skipped, but said (file and line)
    assert [r.run for r in loaded] == ["beta=0", "beta=0.1"]
    r = loaded[1]
    assert r.scores.shape == (3, 2) and np.isnan(r.scores[1:, 0]).all()
    np.testing.assert_allclose(r.scores[:, 1], sa[1, 1])
    assert r.diverged_seeds == [(0, 2000)]


def test_data_own_column_is_the_files_complete_episodes(tmp_path: Path) -> None:
    """The table's "data's own" column: the normalised mean return of the complete
    episodes of the file ``config.json`` names (the trailing cut-off one left out)."""
    from mimoq_jax.data import write_d4rl
    rng = np.random.default_rng(2)
    run = tmp_path / "run"
    write_run(run, "hopper-medium", rng, nan_seed=(0, 0), source="file")
    n = 10
    data = {"observations": np.zeros((n, 11), np.float32),
            "actions": np.zeros((n, 3), np.float32),
            "rewards": np.arange(n, dtype=np.float32),
            "next_observations": np.zeros((n, 11), np.float32),
            "terminals": np.array([0, 0, 1, 0, 0, 0, 1, 0, 0, 0], bool),
            "timeouts": np.zeros(n, bool)}
    path = tmp_path / "data.hdf5"
    write_d4rl(path, data)
    cfg = json.loads((run / "config.json").read_text())
    cfg["identity"]["data"] = {"path": str(path)}
    cfg["ref_scores"] = [0.0, 10.0]
    (run / "config.json").write_text(json.dumps(cfg))
    # Episodes 0+1+2 = 3 and 3+4+5+6 = 18; rows 7-9 are cut off: mean 10.5 -> 105.0.
    assert levels.data_own_score(run) == pytest.approx(105.0)
    md = results.table2_rows(records.load_runs([str(run)]))
    assert md.splitlines()[0].endswith("| data's own |")
    assert all(line.endswith("| 105.0 |") for line in md.splitlines()[2:])
    path.unlink()
    assert levels.data_own_score(run) is None


def test_a_row_has_one_colour_on_every_panel(runs, tmp_path: Path, monkeypatch) -> None:
    """A campaign row drawn on two sets keeps its colour although each panel holds a
    different set of rows (bc only on one set), and different rows never share one."""
    a, _, _, _ = runs
    base = records.load_runs([str(a)])[0]
    made = [dataclasses.replace(base, row=row, set_name=set_name)
            for row, set_name in (("bc", "hopper-mixed"), ("mimoq", "hopper-mixed"),
                                  ("mimoq", "hopper-trpo"), ("td3_bc", "hopper-trpo"))]
    short = plot.short_labels(made)
    colours = plot.curve_colours(made, short)
    assert set(colours) == {"bc", "mimoq", "td3_bc"}
    assert len(set(colours.values())) == 3
    assert [plot.curve_label(r, short) for r in made] == ["bc", "mimoq", "mimoq", "td3_bc"]
    drawn = []
    monkeypatch.setattr(plot, "_band", lambda ax, x, v, colour, label: drawn.append(
        (label.split(" ")[0], colour)))
    plot.plot_learning_curves(made, tmp_path / "curves.png")
    assert len(drawn) == 4 and all(colour == colours[name] for name, colour in drawn)
    many = [dataclasses.replace(base, row=f"row{i:02d}") for i in range(12)]
    assert len(set(plot.curve_colours(many, plot.short_labels(many)).values())) == 12
