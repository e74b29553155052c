"""Tests for the toy 1-D regression: experiments.regression_toy and experiments.regression."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import regression_toy as regression
from mimoq_jax.networks import tile_members

ROOT = Path(__file__).resolve().parents[1]
K, HIDDEN = 4, (8, 8)


def reference_forward(params: dict, x: np.ndarray) -> np.ndarray:
    """Plain NumPy loop over members with explicit ``W_k = W o (v_k s_k^T)``.

    ``x (N, 1)`` -> ``(K, N)``.
    """
    layers = [params[name] for name in sorted(params, key=lambda n: int(n.split("_")[-1]))]
    out = []
    for k in range(K):
        h = np.asarray(x, np.float64)
        for i, p in enumerate(layers):
            w_k = np.asarray(p["kernel"]) * np.outer(p["fast_in"][k], p["fast_out"][k])
            h = h @ w_k + np.asarray(p["bias"][k])
            if i < len(layers) - 1:
                h = np.maximum(h, 0.0)
        out.append(h[:, 0])
    return np.stack(out)


def test_module_matches_member_loop_and_heads_differ_at_init() -> None:
    model = regression.RegressionMIMO(HIDDEN, K)
    x = jnp.linspace(-10.0, 10.0, 33)[:, None]
    params = model.init(jax.random.PRNGKey(0), tile_members(x, K))["params"]
    preds = regression.predict(model, params, x)
    chex.assert_shape(preds, (K, 33))
    np.testing.assert_allclose(preds, reference_forward(params, np.asarray(x)), rtol=1e-5,
                               atol=1e-5)
    # Random-sign fast weights are the only source of diversity: every pair of heads differs.
    fast = np.asarray(params["RankOneDense_0"]["fast_in"])
    assert set(np.unique(fast)) <= {-1.0, 1.0}
    for i in range(K):
        for j in range(i + 1, K):
            assert np.max(np.abs(preds[i] - preds[j])) > 1e-3, (i, j)


def test_make_data_and_spread_stats() -> None:
    x, y = regression.make_data(jax.random.PRNGKey(3), 500, noise=0.0)
    chex.assert_shape(x, (500, 1))
    chex.assert_shape(y, (500,))
    assert float(x.min()) >= -7.0 and float(x.max()) <= 7.0
    np.testing.assert_allclose(y, np.sin(np.asarray(x[:, 0])), atol=1e-6)
    grid = np.linspace(-10, 10, 201)
    preds = np.stack([np.zeros_like(grid), np.where(np.abs(grid) > 7, 2.0, 0.2)])
    stats = regression.spread_stats(grid, preds)  # std of two values = half their distance
    assert stats["spread_inside"] == pytest.approx(0.1)
    assert stats["spread_outside"] == pytest.approx(1.0)
    assert stats["ratio"] == pytest.approx(10.0)


def test_regression_cli_tiny(tmp_path: Path) -> None:
    png, js = tmp_path / "reg.png", tmp_path / "reg.json"
    proc = subprocess.run(
        [sys.executable, "-m", "experiments.regression", "--K=5", "--hidden=32,32",
         "--steps=300", "--num_train=64", "--num_test=201", f"--out={png}", f"--json={js}"],
        cwd=ROOT, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr
    assert "inside [-7, 7]" in proc.stdout and "outside (|x| > 7)" in proc.stdout
    assert png.is_file() and png.stat().st_size > 10_000
    stats = json.loads(js.read_text())
    assert stats["spread_outside"] > stats["spread_inside"] > 0
    assert stats["ratio"] == pytest.approx(stats["spread_outside"] / stats["spread_inside"])
    # It fitted: every head's training MSE is far below the variance of sin on [-7, 7].
    assert max(stats["train_mse_per_head"]) < 0.2
    assert len(set(np.round(stats["train_mse_per_head"], 8))) == 5  # heads still differ


@pytest.mark.parametrize("case", ["hidden", "out_folder", "out_under_file", "json_folder",
                                  "K", "steps"])
def test_bad_input_is_one_line_and_no_traceback(tmp_path: Path, case: str) -> None:
    (tmp_path / "a_file").write_text("x")
    arg, expect = {
        "hidden": ("--hidden=abc", "--hidden"),
        "out_folder": (f"--out={tmp_path}", "is a folder"),
        "out_under_file": (f"--out={tmp_path / 'a_file' / 'reg.png'}", "--out"),
        "json_folder": (f"--json={tmp_path}", "--json"),
        "K": ("--K=1", "--K >= 2"),
        "steps": ("--steps=x", "--steps=x"),
    }[case]
    proc = subprocess.run([sys.executable, "-m", "experiments.regression", arg,
                           f"--out={tmp_path / 'ok.png'}" if "--out" not in arg else arg],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert lines[0].startswith("error:") and expect in lines[0], lines[0]
    assert not (tmp_path / "ok.png").exists()
