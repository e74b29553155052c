"""The paper's toy 1-D regression: does the spread of the MIMO heads grow off the data?

    python -m experiments.regression --out=regression.png --json=regression.json

Fits a rank-one MIMO network (the critic's ``RankOneDense`` stack, input 1 -> K heads) to
a noisy sinusoid observed on ``[-7, 7]`` and queries it on ``[-10, 10]``. Draws every
head, their mean +- 2 std, the data and the true function, and prints the mean std
across heads inside the training range and outside it (``|x| > 7``). The default run
takes well under a minute on a laptop CPU.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from absl import app, flags

from experiments.cli import (check_output_file, configure_cpu_compiles, parse_flags_one_line,
                             quiet_library_logs, run_reporting)

configure_cpu_compiles()

from experiments.config_flags import parse_ints  # noqa: E402 - flags before JAX starts
from mimoq_jax import strict_json
from mimoq_jax.errors import UserError

FLAGS = flags.FLAGS

flags.DEFINE_integer("K", 10, "heads (ensemble members)")
flags.DEFINE_integer("steps", 3000, "full-batch Adam steps")
flags.DEFINE_list("hidden", ["64", "64"], "hidden layer sizes")
flags.DEFINE_float("learning_rate", 3e-3, "Adam learning rate")
flags.DEFINE_integer("seed", 0, "seed of the network init (the data use seed + 1)")
flags.DEFINE_float("noise", 0.1, "std of the Gaussian noise added to sin(x)")
flags.DEFINE_integer("num_train", 256, "training points, uniform in [-7, 7]")
flags.DEFINE_integer("num_test", 401, "test grid points, evenly spaced on [-10, 10]")
flags.DEFINE_string("out", "regression.png", "PNG to write")
flags.DEFINE_string("json", None, "also write the spread statistics here (JSON)")


def plot(path: Path, x_test, preds, x_train, y_train, stats: dict, title: str) -> None:
    """Heads, mean +- 2 std, data, truth (top); std across heads against x (bottom).

    ``x_test (N,)``, ``preds (K, N)``, ``x_train (M,)``, ``y_train (M,)``.
    """
    import matplotlib
    matplotlib.use("Agg")  # no display needed: the figure only goes to a file
    import matplotlib.pyplot as plt
    import numpy as np

    from experiments.regression_toy import TRAIN_RANGE, true_function

    mean, std = preds.mean(axis=0), preds.std(axis=0)
    fig, (ax, ax_s) = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True,
                                   gridspec_kw={"height_ratios": [3, 1]})
    for a in (ax, ax_s):
        a.axvspan(*TRAIN_RANGE, color="0.93", zorder=0)
        a.grid(alpha=0.3)
    ax.fill_between(x_test, mean - 2 * std, mean + 2 * std, color="tab:blue", alpha=0.2,
                    lw=0, label="mean ± 2 std")
    for k, p in enumerate(preds):
        ax.plot(x_test, p, lw=0.7, alpha=0.7, color=plt.cm.tab10(k % 10),
                label="heads $y_k$" if k == 0 else None)
    ax.plot(x_test, true_function(x_test), "k--", lw=1.3, label="true sin(x)")
    ax.plot(x_test, mean, color="tab:blue", lw=2.2, label="mean of heads")
    ax.scatter(x_train, y_train, s=6, color="0.35", alpha=0.6, zorder=3, label="training data")
    # Show the whole +-2 std band, but never so much that the data shrink to a flat line
    # when a head runs far off: at most two data ranges beyond the data.
    lo, hi = float(np.min(y_train)), float(np.max(y_train))
    span = hi - lo
    band_lo, band_hi = float(np.min(mean - 2 * std)), float(np.max(mean + 2 * std))
    ax.set_ylim(max(min(lo, band_lo), lo - 2 * span) - 0.1 * span,
                min(max(hi, band_hi), hi + 2 * span) + 0.1 * span)
    ax.set_ylabel("y")
    ax.set_title(title)
    ax.legend(loc="upper left", fontsize=8, ncol=3, framealpha=0.9)
    ax.text(0.0, 0.03, "training range [-7, 7]", transform=ax.get_xaxis_transform(),
            ha="center", fontsize=8, color="0.4")

    ax_s.plot(x_test, std, color="tab:red", lw=1.5)
    ax_s.set_ylabel("std across heads")
    ax_s.set_xlabel("x")
    ax_s.set_ylim(bottom=0)
    ax_s.set_title(f"mean spread inside {stats['spread_inside']:.3f}, outside "
                   f"{stats['spread_outside']:.3f} (x{stats['ratio']:.1f})", fontsize=9)
    ax_s.set_xlim(x_test[0], x_test[-1])
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv):
    del argv
    quiet_library_logs()
    run_reporting(fit_and_report, verbosity=FLAGS.verbosity)


def fit_and_report() -> None:
    """Check the flags, fit, print the spread statistics, write the figure (and JSON)."""
    if FLAGS.K < 2 or FLAGS.steps < 1 or FLAGS.num_train < 1 or FLAGS.num_test < 3:
        raise UserError("need --K >= 2, --steps >= 1, --num_train >= 1, --num_test >= 3")
    hidden = parse_ints("hidden", FLAGS.hidden)
    if not hidden or min(hidden) < 1:
        raise UserError(f"--hidden: sizes must be >= 1, got {FLAGS.hidden}")
    png = check_output_file("out", FLAGS.out)
    json_path = check_output_file("json", FLAGS.json) if FLAGS.json else None

    import jax
    import jax.numpy as jnp
    import numpy as np

    from experiments import regression_toy as regression

    t0 = time.perf_counter()
    model = regression.RegressionMIMO(hidden, FLAGS.K)
    x, y = regression.make_data(jax.random.PRNGKey(FLAGS.seed + 1), FLAGS.num_train,
                                FLAGS.noise)
    result = regression.fit(model, jax.random.PRNGKey(FLAGS.seed), x, y, FLAGS.steps,
                            FLAGS.learning_rate)
    x_test = np.linspace(*regression.TEST_RANGE, FLAGS.num_test, dtype=np.float32)
    preds = np.asarray(regression.predict(model, result.params, jnp.asarray(x_test)[:, None]))
    train_mse = np.asarray(regression.head_mse(model, result.params, x, y))
    stats = regression.spread_stats(x_test, preds)
    seconds = time.perf_counter() - t0

    print(f"K={FLAGS.K} hidden={list(hidden)} steps={FLAGS.steps} "
          f"({seconds:.1f} s incl. compile); train MSE per head "
          f"{train_mse.mean():.4f} (noise^2 = {FLAGS.noise ** 2:.4f})")
    print(f"mean head spread (std across heads): inside [-7, 7] {stats['spread_inside']:.4f}"
          f" | outside (|x| > 7) {stats['spread_outside']:.4f} | ratio {stats['ratio']:.2f}")
    title = (f"rank-one MIMO, K={FLAGS.K}, hidden {list(hidden)}, {FLAGS.steps} steps, "
             f"{FLAGS.num_train} points, noise {FLAGS.noise:g}")
    plot(png, x_test, preds, np.asarray(x[:, 0]), np.asarray(y), stats, title)
    print(f"wrote {png}")
    if json_path:
        record = {**stats, "K": FLAGS.K, "hidden": list(hidden), "steps": FLAGS.steps,
                  "learning_rate": FLAGS.learning_rate, "seed": FLAGS.seed,
                  "noise": FLAGS.noise, "num_train": FLAGS.num_train,
                  "train_mse_per_head": train_mse.tolist(),
                  "final_loss": float(result.losses[-1]), "seconds": seconds}
        json_path.write_text(strict_json.dumps(record, indent=2) + "\n")  # NaN as null
        print(f"wrote {json_path}")
    if not stats["spread_outside"] > stats["spread_inside"]:
        print("warning: the heads spread no more outside the training range than inside",
              file=sys.stderr)


if __name__ == "__main__":
    app.run(main, flags_parser=parse_flags_one_line)
