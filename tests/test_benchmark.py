"""Smoke test of ``python -m experiments.benchmark`` and tests of its pure helpers.

The subprocess runs every section with tiny settings (no timing is asserted: the figures
of a shared CI machine mean nothing); the helpers are checked against hand computations
and against the parameters the networks really create.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import pytest

from experiments import benchmark
from mimoq_jax import profiling
from mimoq_jax.agent import MIMOQ
from mimoq_jax.config import Config
from mimoq_jax.networks import ensemble_param_count, mimo_param_count

REPO = Path(__file__).resolve().parents[1]
OBS, ACT, HIDDEN = 17, 6, (32, 32)

SECTIONS = ("platform", "settings", "reference_elsewhere", "throughput", "matmul_peak",
            "forward", "argmin", "seeds", "dispatch", "targets", "elapsed_s")
TARGETS = ("split_k10_ms", "tile_k10_ms", "tile_not_slower_than_ensemble",
           "flops_not_below_k1", "pct_of_peak_k10", "argmin_speedup_k10", "seeds8_vmapped",
           "param_bytes_formula", "temp_bytes_k50_mimo-tile", "temp_bytes_k50_mimo-split")


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    """One tiny run of the real program: K = 1 (K = 2 in the arg-min section),
    two seeds, a few steps, 2x32 nets."""
    out = tmp_path_factory.mktemp("bench")
    json_path, plot_path = out / "bench.json", out / "bench.png"
    env = dict(os.environ)
    # Faster (less optimised) CPU compiles: this test checks the program, not its speed.
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0"
                        " --xla_llvm_disable_expensive_passes=true").strip()
    env["JAX_DISABLE_MOST_OPTIMIZATIONS"] = "1"
    env["JAX_PLATFORMS"] = env.get("JAX_PLATFORMS", "cpu")
    cmd = [sys.executable, "-m", "experiments.benchmark", "--quick", "--ks=1", "--repeats=1",
           "--chunk=2", "--min_time=0", "--seeds=1,2", "--seeds_k=1", "--argmin_ks=2",
           "--hidden=32,32", "--batch_size=32", "--dataset_size=500",
           f"--json={json_path}", f"--plot={plot_path}"]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return json.loads(json_path.read_text()), plot_path, proc.stdout


def test_json_has_every_section(smoke):
    results, _, _ = smoke
    for section in SECTIONS:
        assert section in results, section
    assert {t["name"] for t in results["targets"]} == set(TARGETS)
    assert all(t["status"] in ("PASS", "MISS", "SKIP") for t in results["targets"])
    assert results["platform"]["backend"] == jax.default_backend()
    assert results["settings"]["ks"] == [1]


def test_throughput_entries(smoke):
    results, _, _ = smoke
    entries = results["throughput"]
    assert {(e["variant"], e["K"]) for e in entries} == {
        (v, 1) for v in ("mimo-tile", "mimo-split", "ensemble")}
    for e in entries:
        for stat in ("median", "min", "max"):
            assert e["ms_per_update"][stat] > 0
        assert e["ms_per_update"]["min"] <= e["ms_per_update"]["median"] <= \
            e["ms_per_update"]["max"]
        assert e["compile_s"] > 0
        assert e["flops_per_update"] > 0
        assert e["pct_of_matmul_peak"] > 0
        assert e["memory"]["xla"]["temp_size_in_bytes"] > 0
    single = next(e for e in entries if (e["variant"], e["K"]) == ("ensemble", 1))
    assert single["cost_vs_single"] == pytest.approx(1.0)
    assert single["speedup_vs_ensemble"] == pytest.approx(1.0)


def test_parameter_bytes_equal_the_formulas(smoke):
    results, _, _ = smoke
    dims = (OBS + ACT, *HIDDEN, 1)
    for e in results["throughput"]:
        k = e["K"]
        mn = sum(m * n for m, n in zip(dims[:-1], dims[1:]))
        if e["critic"] == "mimo":  # sum(mn + K(m + 2n))
            expected = mn + k * sum(m + 2 * n for m, n in zip(dims[:-1], dims[1:]))
        else:  # K sum(mn + n)
            expected = k * (mn + sum(dims[1:]))
        assert e["memory"]["critic_param_count"] == expected
        assert e["memory"]["critic_param_bytes"] == 4 * expected
        assert e["memory"]["matches_formula"]
    status = {t["name"]: t["status"] for t in results["targets"]}
    assert status["param_bytes_formula"] == "PASS"


def test_other_sections(smoke):
    results, _, stdout = smoke
    assert [row["K"] for row in results["argmin"]] == [2]
    assert results["argmin"][0]["speedup"] > 0
    assert [row["S"] for row in results["seeds"]["rows"]] == [1, 2]
    for row in results["seeds"]["rows"]:
        assert row["vmapped_updates_per_s"]["median"] > 0
        assert row["sequential_updates_per_s"]["median"] > 0
    assert results["dispatch"]["steps"] == 2
    assert results["dispatch"]["speedup"] > 0
    assert {(e["variant"], e["K"]) for e in results["forward"]} == {
        (v, 1) for v in ("mimo-tile", "mimo-split", "ensemble")}
    assert results["matmul_peak"]["peak_flops_per_s"] > 0
    for marker in ("== full update", "== memory", "== targets", "measured elsewhere"):
        assert marker in stdout


def test_plot_written(smoke):
    _, plot_path, _ = smoke
    assert plot_path.exists()
    assert plot_path.stat().st_size > 10_000
    assert plot_path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# ------------------------------------------------------------------ pure helpers
@pytest.mark.parametrize("critic", ["mimo", "ensemble"])
@pytest.mark.parametrize("k", [1, 3, 10])
def test_formula_matches_the_networks(critic, k):
    agent = MIMOQ(Config(critic=critic, num_members=k, hidden_dims=HIDDEN,
                         actor_hidden_dims=HIDDEN), OBS, ACT)
    params = jax.eval_shape(agent.init, jax.random.PRNGKey(0)).critic_params
    dims = profiling.layer_dims(OBS + ACT, HIDDEN)
    count = profiling.critic_param_formula(critic, dims, k)
    assert profiling.tree_size(params) == count
    assert profiling.tree_bytes(params) == 4 * count
    library = mimo_param_count if critic == "mimo" else ensemble_param_count
    assert count == library(dims, k)


def test_split_batch_size():
    assert profiling.split_batch_size(256, 1) == 256
    assert profiling.split_batch_size(256, 2) == 256
    assert profiling.split_batch_size(256, 5) == 255
    assert profiling.split_batch_size(256, 10) == 260
    assert profiling.split_batch_size(256, 20) == 260
    assert profiling.split_batch_size(256, 50) == 250
    assert profiling.split_batch_size(8, 50) == 50
    for k in (1, 2, 3, 5, 7, 10, 20, 50):
        assert profiling.split_batch_size(256, k) % k == 0


def test_summaries_and_flop_correction():
    assert profiling.summarize([3.0, 1.0, 2.0]) == {"median": 2.0, "min": 1.0, "max": 3.0,
                                                     "n": 3}
    assert profiling.ratio(1.0, 0.0) is None and profiling.ratio(None, 1.0) is None
    # XLA counts the lazy actor cond as always taken; it runs every 2nd update.
    assert profiling.average_update_flops(10.0, 4.0, 2) == 8.0
    assert profiling.average_update_flops(10.0, 4.0, 1) == 10.0
    assert profiling.average_update_flops(None, 4.0, 2) is None
    assert profiling.matmul_flops(2, 3, 4) == 48.0


def test_cost_analysis_accepts_dict_and_list():
    class Fake:
        def __init__(self, value):
            self.value = value

        def cost_analysis(self):
            return self.value

    assert profiling.flops_of(Fake({"flops": 5.0, "bytes accessed": 2.0})) == 5.0
    assert profiling.flops_of(Fake([{"flops": 2.0}, {"flops": 3.0}])) == 5.0
    assert profiling.flops_of(Fake(None)) is None
    assert profiling.flops_of(Fake({"flops": -1.0})) is None


def test_loop_flops_count_the_body_once():
    """What ``average_update_flops`` relies on: XLA's count of a scan is its body's."""
    f = lambda x, n: jax.lax.fori_loop(0, n, lambda _, y: y @ y, x)
    x = jax.numpy.ones((8, 8))
    one = profiling.flops_of(jax.jit(lambda x: f(x, 1)).lower(x))
    many = profiling.flops_of(jax.jit(lambda x: jax.lax.scan(
        lambda y, _: (y @ y, None), x, None, length=7)[0]).lower(x))
    assert one is not None and many == pytest.approx(one, rel=0.05)


def _entry(variant, k, ms, flops_per_s=None, temp_vs_ensemble=None, matches=True):
    return {"variant": variant, "K": k, "ms_per_update": {"median": ms},
            "flops_per_s": flops_per_s, "pct_of_matmul_peak": 70.0 if k == 10 else 50.0,
            "memory": {"matches_formula": matches, "temp_vs_ensemble": temp_vs_ensemble}}


def test_targets_pass_miss_skip():
    results = {"throughput": [
        _entry("mimo-tile", 1, 5.0, 1e9), _entry("mimo-tile", 10, 20.0, 2e9),
        _entry("mimo-tile", 50, 80.0, 1.5e9, temp_vs_ensemble=0.3),
        _entry("mimo-split", 10, 9.0), _entry("mimo-split", 50, 10.0, temp_vs_ensemble=0.6),
        _entry("ensemble", 1, 4.0), _entry("ensemble", 10, 30.0), _entry("ensemble", 50, 90.0)],
        "argmin": [{"K": 10, "speedup": 2.5}], "seeds": {"rows": [{"S": 4, "speedup": 2.0}]}}
    status = {t["name"]: t["status"] for t in benchmark.evaluate_targets(results)}
    assert status == {
        "split_k10_ms": "MISS", "tile_k10_ms": "PASS",
        "tile_not_slower_than_ensemble": "MISS",  # 5.0 > 4.0 at K = 1
        "flops_not_below_k1": "PASS", "pct_of_peak_k10": "PASS",
        "argmin_speedup_k10": "PASS", "seeds8_vmapped": "SKIP",  # S = 8 not run
        "param_bytes_formula": "PASS", "temp_bytes_k50_mimo-tile": "PASS",
        "temp_bytes_k50_mimo-split": "MISS"}
    assert {t["status"] for t in benchmark.evaluate_targets({})} <= {"SKIP"}
