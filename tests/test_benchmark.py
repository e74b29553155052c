"""Tests of the benchmark machinery (``experiments.benchmarking``) and one smoke run of
``python -m experiments.benchmark``.

No timing is asserted (the figures of a shared machine mean nothing in a test); what is
checked is that the timed code computes what the training loop computes, that the
targets are decided from the figures, and that the program writes its report, JSON and
figure.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from experiments.benchmarking import profiling, resolve
from experiments.benchmarking.end_to_end import overall_rate
from experiments.benchmarking.fixtures import (ALGO_OF_CRITIC, build_agent, fresh_state,
                                               synthetic_data, variant_config)
from experiments.benchmarking.report import format_report, to_jsonable
from experiments.benchmarking.seed_candidates import lax_map_chunk
from experiments.benchmarking.sections import argmin_speedup_bound
from experiments.benchmarking.table3 import paper_config, paper_ratios
from experiments.benchmarking.targets import evaluate_targets
from mimoq_jax import seeds as seeds_lib
from mimoq_jax.algorithms import make_agent
from mimoq_jax.config import Config, preset_for

REPO = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------- settings
def test_resolve_fills_defaults_and_keeps_overrides():
    quick = resolve({}, quick=True)
    assert quick.ks == (1, 10) and quick.obs_dim == 11 and quick.act_dim == 3
    assert "algorithms" not in quick.sections and "end_to_end" in quick.sections
    s = resolve({"ks": (10, 2), "chunk": 7, "sections": ("throughput",), "seeds": None})
    assert s.ks == (1, 2, 10)  # the single-network baseline is always there
    assert s.chunk % Config.policy_freq == 0 and s.chunk >= 7  # whole actor periods
    assert s.seeds == (1, 2, 4, 8) and s.dataset_size == 1_000_000
    with pytest.raises(ValueError, match="sections: unknown"):
        resolve({"sections": ("throughput", "nope")})
    assert s.variants == ("mimo-tile", "mimo-split", "ensemble")
    # the ensemble (the K = 1 baseline) is always measured
    assert resolve({"variants": ("mimo-tile",)}).variant_rows() == (
        ("mimo-tile", "mimo", "tile"), ("ensemble", "ensemble", "tile"))
    with pytest.raises(ValueError, match="variants: unknown"):
        resolve({"variants": ("mimo-tile", "nope")})


def test_layer_norm_reaches_every_critic_variant():
    """``critic_layer_norm`` puts a LayerNorm into every variant's critic (MIMO and the
    ensemble alike: the ratios stay like for like); off by default."""
    assert not resolve({}, quick=True).critic_layer_norm
    settings = resolve({"critic_layer_norm": True, "hidden": (8,), "batch_size": 8},
                       quick=True)

    def layer_norms(config):
        params = fresh_state(build_agent(config, settings.obs_dim,
                                         settings.act_dim)).critic_params
        paths = jax.tree_util.tree_flatten_with_path(params)[0]
        return [p for p, _ in paths if "LayerNorm" in jax.tree_util.keystr(p)]

    bare = dataclasses.replace(settings, critic_layer_norm=False)
    for name, critic, batching in settings.variant_rows():
        assert layer_norms(variant_config(settings, critic, batching, 2)), name
        assert not layer_norms(variant_config(bare, critic, batching, 2)), name


# -------------------------------------------------------------- seed candidates
@pytest.mark.slow  # two chunk compiles of a benchmark-only candidate
def test_lax_map_candidate_equals_vmapped_seeds():
    """The ``lax.map`` candidate runs each seed's un-vmapped update: same parameters and
    metrics as the vmapped path (so its timing is of the same work)."""
    agent = make_agent(Config(num_members=2, hidden_dims=(8,), actor_hidden_dims=(8,),
                              batch_size=8), 3, 2)
    data = synthetic_data(64, 3, 2)
    state = seeds_lib.init_seeds(agent, seeds_lib.seed_keys(0, 2))
    mapped, m_mapped = lax_map_chunk(agent, 3)(state, data, np.int32(3))
    vmapped, m_vmapped = seeds_lib.vmapped_chunk(agent, 3)(state, data, np.int32(3))
    assert int(mapped.step) == int(vmapped.step) == 3
    jax.tree.map(lambda a, b: np.testing.assert_allclose(np.asarray(a), np.asarray(b),
                                                         rtol=1e-4, atol=1e-5),
                 mapped.critic_params, vmapped.critic_params)
    np.testing.assert_allclose(np.asarray(m_mapped["critic_loss"]),
                               np.asarray(m_vmapped["critic_loss"]), rtol=1e-4)
    # The two seeds really differ, so the check is not vacuous.
    leaf = jax.tree.leaves(mapped.critic_params)[0]
    assert not np.allclose(np.asarray(leaf[0]), np.asarray(leaf[1]))


# ------------------------------------------------------------------ small helpers
def test_overall_rate_is_updates_over_summed_time():
    # Two chunks of 10 updates at 10/s and 20/s take 1.5 s: 20 / 1.5 updates/s.
    assert overall_rate([10.0, 20.0], 10) == pytest.approx(20 / 1.5)
    assert overall_rate([], 10) is None


def test_argmin_bound_and_paper_ratios():
    assert argmin_speedup_bound(10) == pytest.approx(2 / 1.3)
    assert argmin_speedup_bound(1_000_000) == pytest.approx(2.0, rel=1e-5)
    ratios = paper_ratios()
    assert ratios["mimoq"] == {"time": 1.0, "memory": 1.0}
    assert ratios["cql"]["time"] == pytest.approx(1.82, abs=0.005)  # 32.4 / 17.8
    assert ratios["pbrl"]["time"] == pytest.approx(103.0 / 17.8)
    assert ratios["pbrl"]["memory"] == pytest.approx(1.8 / 0.97)


def test_table3_times_every_algorithm_at_its_published_settings():
    """MIMO-Q's row is the paper's method, not the default preset (whose LayerNorm and
    data term are not in the paper), and the benchmark's sizes override a preset's."""
    settings = resolve({"hidden": (64, 64), "batch_size": 32})
    mimoq = paper_config("mimoq", "hopper", settings)
    paper = preset_for("mimoq", "medium", "hopper", preset="paper")
    assert not mimoq.critic_layer_norm and mimoq.bc_term == "likelihood"
    assert mimoq.entropy_bonus and not mimoq.beta_q_scaled
    assert all(getattr(mimoq, k) == v for k, v in paper.items()
               if k not in ("batch_size", "hidden_dims", "actor_hidden_dims"))
    assert (mimoq.hidden_dims, mimoq.actor_hidden_dims, mimoq.batch_size) == ((64, 64),
                                                                             (64, 64), 32)
    cql = paper_config("cql", "hopper", settings)
    assert cql.cql_alpha == preset_for("cql", "medium", "hopper")["cql_alpha"]


def test_to_jsonable():
    out = to_jsonable({1: np.float32(2.5), "a": (np.int64(3), float("nan"))})
    assert out == {"1": 2.5, "a": [3, None]}
    json.dumps(out)


def test_critic_formula_is_the_networks_and_matches_the_parameters():
    for critic, k in (("mimo", 1), ("mimo", 5), ("ensemble", 3)):
        for layer_norm in (False, True):
            agent = make_agent(Config(algo=ALGO_OF_CRITIC[critic], num_members=k,
                                      hidden_dims=(16, 8), actor_hidden_dims=(8,),
                                      critic_layer_norm=layer_norm), 4, 2)
            params = jax.eval_shape(agent.init, jax.random.PRNGKey(0)).critic_params
            count = profiling.critic_param_formula(
                critic, profiling.layer_dims(6, (16, 8)), k, layer_norm)
            assert profiling.tree_size(params) == count, (critic, k, layer_norm)
    with pytest.raises(ValueError):
        profiling.critic_param_formula("dense", (4, 1), 1)


# -------------------------------------------------------------------- targets
def _throughput(variant, k, ms, matches=True):
    return {"variant": variant, "K": k, "ms_per_update": {"median": ms},
            "memory": {"matches_formula": matches}}


def _loop(variant, k, ms, ratio):
    return {"variant": variant, "K": k, "ms_per_update": ms, "loop_over_throughput": ratio}


def test_targets_are_decided_by_the_figures():
    results = {
        "throughput": [_throughput("mimo-tile", 1, 5.0), _throughput("ensemble", 1, 4.0),
                       _throughput("mimo-tile", 10, 20.0), _throughput("ensemble", 10, 30.0),
                       _throughput("mimo-split", 10, 7.5, matches=False)],
        "end_to_end": [_loop("mimo-tile", 10, 23.0, 1.15), _loop("ensemble", 10, 22.0, 0.9)],
        "seeds": {"rows": [{"candidate": "per_seed_all", "S": 1, "ratio": 0.97},
                           {"candidate": "per_seed_all", "S": 4, "ratio": 1.1},
                           {"candidate": "vmap_1dev", "S": 8, "ratio": 2.0},
                           {"candidate": "per_seed_all", "S": 8, "ratio": 0.9}]},
        "argmin": [{"K": 10, "speedup": 1.2, "bound": 2 / 1.3}]}
    status = {t["name"]: t["status"] for t in evaluate_targets(results)}
    assert status == {
        "split_k10_ms": "PASS",  # 7.5 <= 8
        "tile_not_slower_than_ensemble": "MISS",  # 5.0 > 4.0 at K = 1
        "loop_agrees_k10": "MISS",  # 15 % off
        "loop_tile_not_slower_than_ensemble": "MISS",  # 23 > 22
        "one_seed_as_unvmapped": "PASS",  # 0.97 >= 0.95
        "seeds4_pay": "PASS",
        "seeds8_pay": "MISS",  # the default path's 0.9, not vmap's 2.0
        "argmin_k10_near_bound": "MISS",  # 1.2 < 0.8 * 1.54
        "param_bytes_formula": "MISS"}
    assert {t["status"] for t in evaluate_targets({})} == {"SKIP"}


def test_the_figure_of_a_run_without_the_cost_sections_is_written(tmp_path):
    """Only the dispatch section (nothing on the K axes): the cost panels are left empty
    instead of failing to scale a log axis with no data on it."""
    from experiments.benchmarking.plot import write_plot
    results = {"platform": {"backend": "cpu", "device_kind": "cpu", "threads_available": 2,
                            "load_average_start": [0.5]},
               "settings": {"batch_size": 8, "hidden": [8]},
               "dispatch": {"K": 1, "rows": []}}
    path = tmp_path / "bench.png"
    write_plot(results, str(path))
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# ------------------------------------------------------------------ the program
def run_program(tmp_path, sections: str, variants: str | None = None,
                extra: tuple[str, ...] = ()):
    """One tiny run of the real program (K = 1, 2x8 nets): its stdout and its JSON; the
    report, the JSON and the figure are written."""
    json_path, plot_path = tmp_path / "bench.json", tmp_path / "bench.png"
    env = dict(os.environ)
    # Faster (less optimised) CPU compiles: this test checks the program, not its speed.
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0"
                        " --xla_llvm_disable_expensive_passes=true").strip()
    env["JAX_PLATFORMS"] = env.get("JAX_PLATFORMS", "cpu")
    cmd = [sys.executable, "-m", "experiments.benchmark", "--quick", "--ks=1",
           "--repeats=1", "--chunk=2", "--min_time=0", "--seeds=1", "--seeds_k=1",
           "--seeds_chunk=2", "--hidden=8", "--batch_size=8", "--dataset_size=200",
           "--end_to_end_ks=1", "--end_to_end_chunk=2", "--end_to_end_chunks=1",
           f"--sections={sections}", f"--json={json_path}", f"--plot={plot_path}",
           *([f"--variants={variants}"] if variants else []), *extra]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=1800)  # catches a hang only (a loaded machine is slow)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    results = json.loads(json_path.read_text())
    assert results["platform"]["device_count"] == os.cpu_count()  # the host was split
    names = variants.split(",") + ["ensemble"] if variants else [
        "mimo-tile", "mimo-split", "ensemble"]
    assert {(e["variant"], e["K"]) for e in results["throughput"]} == {
        (name, 1) for name in names}
    assert all(e["strategy"] == "per_seed" for e in results["throughput"])
    for marker in ("== full update", "== targets"):
        assert marker in proc.stdout
    assert format_report(results).splitlines()[0].startswith("platform: cpu")
    assert plot_path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    return proc.stdout, results


def test_program_smoke(tmp_path):
    """The program end to end with one section and one MIMO variant (the ensemble, the
    baseline, comes with it), LayerNorm critics: report, JSON and figure."""
    stdout, results = run_program(tmp_path, "throughput", variants="mimo-tile",
                                  extra=("--critic_layer_norm",))
    assert results["settings"]["critic_layer_norm"] is True
    assert "(LayerNorm critics)" in stdout


@pytest.mark.slow  # about a minute of compiling: every variant of three sections
def test_program_smoke_every_section(tmp_path):
    """The throughput, end-to-end and seeds sections in one run."""
    stdout, results = run_program(tmp_path, "throughput,end_to_end,seeds")
    loop = {e["variant"]: e for e in results["end_to_end"]}
    assert set(loop) == {"mimo-tile", "mimo-split", "ensemble"}
    assert all(len(e["chunk_updates_per_s"]) == 1 for e in loop.values())
    candidates = {r["candidate"] for r in results["seeds"]["rows"]}
    assert {"vmap_1dev", "lax_map_1dev", "per_seed_1dev", "per_seed_all"} <= candidates
    for marker in ("== end to end", "== seeds"):
        assert marker in stdout
