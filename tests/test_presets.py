"""Named presets: the paper's MIMO-Q one word away, the project's variant under its own name,
the comparators' per-dataset settings as their references publish them, and the README's
ablation commands building exactly the paper's cells (read from the README itself and run
through ``experiments.train --dry_run`` in one subprocess)."""

from __future__ import annotations

import dataclasses
import json
import re
import shlex

import pytest

from mimoq_jax.config import (DATASET_KINDS, PRESETS, VARIANTS, Config, default_preset,
                              method_summary, preset_for, preset_names, preset_reason)
from tests.conftest import REPO
from tests.programs import run_programs

def readme_block(title: str) -> str:
    """The bash block that follows the line starting with ``# <title>`` in the README."""
    text = (REPO / "README.md").read_text()
    start = text.index(f"# {title}")
    return text[start:text.index("```", start)]


def train_args(command: str) -> list[str]:
    """``python -m experiments.train ARGS`` (continuation lines joined) -> ARGS."""
    words = shlex.split(command.replace("\\\n", " "))
    i = words.index("experiments.train")
    return [w for w in words[i + 1:] if not w.startswith("--out")]


def test_readme_table5_cells_are_the_papers_four_cells():
    block = readme_block("Table 5")
    cells = shlex.split(re.search(r"for cell in (.*?); do", block).group(1))
    command = re.search(r"do\n(.*?)\ndone", block, re.S).group(1)
    cases = []
    for cell in cells:
        args = [a for w in train_args(command) for a in (cell.split() if w == "$cell" else [w])]
        cases.append(args + ["--dry_run"])
    results = run_programs(cases)
    seen = set()
    for cell, res in zip(cells, results):
        assert res["code"] == 0, res["stderr"]
        (line,) = res["stdout"].splitlines()
        run = json.loads(line)
        cfg = run["config"]
        assert run["preset"] == "paper" and not cfg["beta_q_scaled"], cell
        assert cfg["algo"] == "mimoq" and cfg["num_members"] == 10
        seen.add((cfg["entropy_bonus"], cfg["beta"] > 0))
        assert ("--noentropy_bonus" in cell) != cfg["entropy_bonus"], cell
        assert ("--beta=0" in cell) == (cfg["beta"] == 0), cell
        assert "the paper's form" in run["method"]
    assert seen == {(True, True), (True, False), (False, True), (False, False)}


def test_readme_table4_sweep_runs_the_paper_form_for_each_k():
    block = readme_block("Table 4")
    command = block[block.index("python -m experiments.train"):block.index("python -m "
                                                                           "experiments.plot")]
    (res,) = run_programs([train_args(command) + ["--dry_run"]])
    assert res["code"] == 0, res["stderr"]
    runs = [json.loads(line) for line in res["stdout"].splitlines()]
    assert [r["config"]["num_members"] for r in runs] == [2, 5, 10, 15, 20]
    for r in runs:
        assert r["config"]["entropy_bonus"] and not r["config"]["beta_q_scaled"]
        assert r["config"]["beta"] > 0 and r["env"] == "walker2d-medium-expert"


def test_dry_run_of_the_default_names_the_variant_and_demo_k_is_mimoq_only():
    results = run_programs([["--env=hopper-medium", "--dry_run"], ["--dry_run"],
                        ["--algo=cql", "--dry_run"], ["--algo=edac", "--dry_run"],
                        ["--env=hopper-medium", "--algo=edac", "--preset=qscaled",
                         "--dry_run"]])
    default, demo, demo_cql, demo_edac, refused = results
    run = json.loads(default["stdout"])
    assert run["preset"] == "ln_sqmean" and run["config"]["beta_q_scaled"]
    assert run["config"]["bc_term"] == "squashed_mean" and run["config"]["beta"] == 0.8
    assert run["config"]["entropy_bonus"] and run["config"]["critic_layer_norm"]
    assert run["config"]["alpha_max"] == 1.0 and run["config"]["action_clip_eps"] == 0.01
    assert ("LayerNorm critic, alpha <= 1, likelihood actions clipped at 1 - 0.01, beta weighs "
            "-||a - tanh(mean)||^2 / 2, the std left out (not in the paper)") in run["method"]
    assert json.loads(demo["stdout"])["config"]["num_members"] == 5
    assert json.loads(demo_cql["stdout"])["config"]["num_members"] == 2  # CQL's own 2 critics
    # the demo data is hopper-medium-replay: EDAC's hopper N = 50
    assert json.loads(demo_edac["stdout"])["config"]["num_members"] == 50
    assert json.loads(demo_edac["stdout"])["config"]["hidden_dims"] == [128, 128]
    assert refused["code"] == 2 and "--preset=qscaled" in refused["stderr"]
    assert len(refused["stderr"].strip().splitlines()) == 1


# ------------------------------------------------------------------ the tables themselves
def test_mimoq_paper_and_variant_presets():
    assert preset_names("mimoq") == ("paper", "qscaled", "paper_ln", "ln_sqmean")
    assert default_preset("mimoq") == "ln_sqmean"
    assert preset_names("edac") == ("paper",) and default_preset("edac") == "paper"
    for kind in DATASET_KINDS:
        paper = dataclasses.replace(Config(), **preset_for("mimoq", kind, preset="paper"))
        assert paper.entropy_bonus and not paper.beta_q_scaled and paper.num_members == 10
        assert 0 <= paper.beta <= (1000 if kind == "expert" else 1), kind
        assert preset_reason("mimoq", kind, preset="paper")
    assert preset_for("mimoq", "medium", preset="paper")["beta"] == 1.0
    variant = preset_for("mimoq", "medium", preset="qscaled")
    assert variant["beta_q_scaled"] and not variant["entropy_bonus"]
    # paper_ln: the paper's settings on every kind, plus LayerNorm, alpha <= 1 and the clip.
    for kind in DATASET_KINDS:
        assert preset_for("mimoq", kind, preset="paper_ln") == {
            **preset_for("mimoq", kind, preset="paper"), "critic_layer_norm": True,
            "alpha_max": 1.0, "action_clip_eps": 0.01}
    # ln_sqmean, the default: paper_ln with the data term's std left out, at 0.8 x mean|Q|;
    # 0 on random; K = 5 on medium-replay.
    for kind in DATASET_KINDS:
        sq = preset_for("mimoq", kind)
        assert sq == {**preset_for("mimoq", kind, preset="paper_ln"), "bc_term": "squashed_mean",
                      "beta_q_scaled": True, "beta": 0.0 if kind == "random" else 0.8,
                      "num_members": 5 if kind == "medium-replay" else 10}, kind
    with pytest.raises(ValueError, match="no preset 'qscaled'"):
        preset_for("cql", "medium", preset="qscaled")
    assert all("reason" in e for v in VARIANTS.values() for t in v.values() for e in t.values())


def test_method_summary_names_each_table5_cell_and_the_variant():
    paper = dataclasses.replace(Config(), **preset_for("mimoq", "medium", preset="paper"))
    assert "entropy + likelihood" in method_summary(paper)
    assert "entropy only" in method_summary(dataclasses.replace(paper, beta=0.0))
    assert "likelihood only" in method_summary(dataclasses.replace(paper, entropy_bonus=False))
    assert "neither" in method_summary(dataclasses.replace(paper, entropy_bonus=False,
                                                           beta=0.0))
    scaled = dataclasses.replace(paper, beta_q_scaled=True)
    assert "x mean|Q|" in method_summary(scaled) and "not the paper" in method_summary(scaled)
    ln = dataclasses.replace(paper, critic_layer_norm=True, alpha_max=1.0)
    assert ("LayerNorm critic, alpha <= 1 (not in the paper) -- the paper's form with those "
            "additions, Table-5 cell: entropy + likelihood") in method_summary(ln)


@pytest.mark.parametrize("env,kind,n", [
    ("hopper", "medium", 500), ("hopper", "medium-replay", 200),
    ("hopper", "medium-expert", 200), ("walker2d", "medium", 20),
    ("walker2d", "medium-expert", 20), ("halfcheetah", "medium-replay", 10)])
def test_sac_n_members_as_corl_publishes(env, kind, n):
    assert preset_for("sac_n", kind, env)["num_members"] == n
    assert "CORL" in preset_reason("sac_n", kind, env)


def test_pbrl_decays_the_ood_weight_only_where_the_authors_do():
    for kind in ("random", "medium", "medium-replay"):
        p = preset_for("pbrl", kind)
        assert (p["pbrl_ood_start"], p["pbrl_ood_mid"], p["pbrl_ood_min"]) == (5.0, 1.0, 0.2)
    me = preset_for("pbrl", "medium-expert")
    assert (me["pbrl_ood_start"], me["pbrl_ood_mid"], me["pbrl_ood_min"]) == (5.0, 1.0, 1.0)
    ex = preset_for("pbrl", "expert")
    assert ex["pbrl_ood_start"] == ex["pbrl_ood_mid"] == ex["pbrl_ood_min"] == 2.0
    assert "PBRL" in preset_reason("pbrl", "medium-expert")
    assert set(PRESETS["pbrl"]) >= set(DATASET_KINDS)
