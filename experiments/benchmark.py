r"""Is MIMO-Q as cheap as one network, where users run it? Throughput, the training loop,
seeds, memory, and the paper's Table 3 -- all measured side by side in one run.

    python -m experiments.benchmark --quick --json=/tmp/bench.json --plot=/tmp/bench.png
    python -m experiments.benchmark --json=bench.json --plot=bench.png     # full
    python -m experiments.benchmark --sections=algorithms                  # Table 3

Sections (``--sections``; ``algorithms`` only when asked for):

* throughput  full updates through the training path (``seeds.init_seeds`` +
              ``SeedRunner.chunk`` on a device dataset of ``--dataset_size`` rows, the
              diagnostics after each call) for MIMO ``tile``, MIMO ``split`` and the naive
              ``ensemble`` at each K; XLA's FLOPs, % of the measured matmul peak, memory.
* end_to_end  the training loop itself (evaluation off): its own updates/s, beside the
              throughput figure of the same configuration.
* forward     the critic's K-head forward alone (the paper's figure).
* argmin      the actor step with the arg-min-only backward against plain ``jnp.min``.
* seeds       every way of running S seeds in one process, against S x one seed.
* dispatch    one chunk of D updates against D calls of a chunk of one.
* algorithms  ms per gradient step and peak memory of every algorithm at its published
              settings, HalfCheetah and Hopper shapes, as ratios to MIMO-Q beside the
              paper's Table 3.

The host is split into one XLA device per core before JAX starts, as ``experiments.train``
does; the seeds section measures its one-device candidates on the first device.
"""

from __future__ import annotations

from experiments.cli import configure_cpu_compiles, configure_host_devices

configure_host_devices()
configure_cpu_compiles()

import dataclasses  # noqa: E402 - JAX must not start before the host is split
from pathlib import Path  # noqa: E402
from typing import Sequence  # noqa: E402

from absl import app, flags  # noqa: E402

from experiments.cli import parse_flags_one_line, run_reporting  # noqa: E402
from mimoq_jax.errors import UserError  # noqa: E402

FLAGS = flags.FLAGS
flags.DEFINE_bool("quick", False, "A subset (K = 1, 10; S = 1, 2; fewer repeats and steps).")
flags.DEFINE_string("json", None, "Write every figure to this JSON file.")
flags.DEFINE_string("plot", None, "Write the benchmark figure to this PNG file.")
flags.DEFINE_list("sections", None, "Comparisons to run (default: all but algorithms).")
flags.DEFINE_list("variants", None, "Critic variants of the throughput, end-to-end and "
                  "forward sections, of mimo-tile, mimo-split, ensemble (default: all); the "
                  "ensemble, whose K = 1 is the dense-net baseline, is always added.")
flags.DEFINE_list("ks", None, "Ensemble sizes K (default 1,2,5,10,20,50; quick 1,10); "
                  "K = 1, the single-network baseline, is always added.")
flags.DEFINE_integer("repeats", None, "Timed repeats per figure (default 5; quick 3).")
flags.DEFINE_integer("chunk", None, "Updates per chunk call (default 50; quick 10).")
flags.DEFINE_float("min_time", None, "Each timed repeat lasts at least this many seconds "
                   "(default 1.0; quick 0.2).")
flags.DEFINE_list("seeds", None, "Seed counts S (default 1,2,4,8; quick 1,2).")
flags.DEFINE_integer("seeds_k", 10, "K of the MIMO tile agent in the seeds comparison.")
flags.DEFINE_integer("seeds_chunk", None, "Updates per seed per call in the seeds "
                     "comparison (default 20; quick 2).")
flags.DEFINE_list("argmin_ks", None, "K of the arg-min comparison (default 10,50; quick 10).")
flags.DEFINE_integer("dispatch_steps", None, "D of the dispatch comparison (default 1000; "
                     "quick: --chunk).")
flags.DEFINE_integer("dispatch_k", 1, "K of the MIMO tile agent in the dispatch comparison.")
flags.DEFINE_list("end_to_end_ks", None, "K of the training-loop rows (default 1,2,10; "
                  "quick 10).")
flags.DEFINE_integer("end_to_end_chunks", None, "Timed chunks of the training loop, after "
                     "the one that compiles (default 4; quick 3).")
flags.DEFINE_integer("end_to_end_chunk", None, "Updates per training-loop chunk "
                     "(default: --chunk, the executable the throughput section timed).")
flags.DEFINE_list("algorithms", None, "Algorithms of the Table 3 section (default: all).")
flags.DEFINE_integer("algorithm_steps", None, "Gradient steps per call in the Table 3 "
                     "section (default 20; quick 4).")
flags.DEFINE_integer("batch_size", 256, "Mini-batch B (split rounds it to a multiple of K).")
flags.DEFINE_bool("critic_layer_norm", False, "A LayerNorm after every hidden ReLU of every "
                  "critic variant, as MIMO-Q's default preset trains (off: the bare "
                  "architectures the paper compares).")
flags.DEFINE_list("hidden", ["256", "256", "256"], "Hidden widths of critic and actor.")
flags.DEFINE_integer("obs_dim", 11, "Observation size (Hopper: 11; HalfCheetah: 17).")
flags.DEFINE_integer("act_dim", 3, "Action size (Hopper: 3; HalfCheetah: 6).")
flags.DEFINE_integer("dataset_size", 1_000_000, "Rows of the synthetic on-device dataset.")

INT_LISTS = ("ks", "seeds", "argmin_ks", "end_to_end_ks", "hidden")
PASSED = ("repeats", "chunk", "min_time", "seeds_k", "seeds_chunk", "dispatch_steps",
          "dispatch_k", "end_to_end_chunks", "end_to_end_chunk", "algorithm_steps",
          "batch_size", "obs_dim", "act_dim", "dataset_size")


def positive_ints(name: str, values: list[str] | None) -> tuple[int, ...] | None:
    """``--name=1,2,10`` as integers, each >= 1; ``UserError`` naming the flag otherwise."""
    if values is None:
        return None
    try:
        ints = tuple(int(v) for v in values)
    except ValueError:
        raise UserError(f"--{name}: expected comma-separated integers, got "
                        f"{','.join(values)!r}") from None
    if not ints or min(ints) < 1:
        raise UserError(f"--{name}: every value must be >= 1, got {','.join(values)!r}")
    return ints


def settings_from_flags():
    """Flags over the quick / full defaults; every count refused below 1 (and
    ``--min_time`` below 0; 0 times each repeat once) before anything is measured."""
    from experiments.benchmarking import SECTIONS, resolve
    from experiments.benchmarking.settings import VARIANT_NAMES
    overrides = {name: getattr(FLAGS, name) for name in PASSED}
    for name in PASSED:
        value = overrides[name]
        if value is not None and (value < 0 if name == "min_time" else value < 1):
            raise UserError(f"--{name} must be {'>= 0' if name == 'min_time' else '>= 1'}, "
                            f"got {value}")
    for name, known in (("sections", SECTIONS), ("algorithms", None),
                        ("variants", VARIANT_NAMES)):
        if getattr(FLAGS, name) == []:  # --sections= : no section at all, not the default
            raise UserError(f"--{name}: empty; name one or more"
                            + (f" of {', '.join(known)}" if known else "")
                            + f", or leave --{name} out for the default")
    for name in INT_LISTS:
        overrides[name] = positive_ints(name, getattr(FLAGS, name))
    overrides["critic_layer_norm"] = FLAGS.critic_layer_norm
    overrides["sections"] = (None if FLAGS.sections is None
                             else tuple(s.strip() for s in FLAGS.sections))
    overrides["algorithms"] = (None if FLAGS.algorithms is None
                               else tuple(a.strip() for a in FLAGS.algorithms))
    overrides["variants"] = (None if FLAGS.variants is None
                             else tuple(v.strip() for v in FLAGS.variants))
    try:
        return resolve(overrides, quick=FLAGS.quick)
    except ValueError as e:  # the message starts with the setting's name
        raise UserError(f"--{e}") from None


def synthetic_dataset(data: dict, obs_dim: int, act_dim: int):
    """The loop's ``Dataset`` around synthetic arrays: a Hopper-like spec with these sizes,
    never evaluated (the end-to-end row runs with evaluation off)."""
    from mimoq_jax.data import parse_env_name
    from mimoq_jax.data.eval_env import EvalEnv
    from mimoq_jax.data.sources import Dataset
    spec = dataclasses.replace(parse_env_name("hopper-medium"), obs_dim=obs_dim,
                               act_dim=act_dim)
    data = {**data, "timeouts": data["terminals"] * 0}
    return Dataset(data, spec, "synthetic", "synthetic benchmark data",
                   {"rows": int(data["rewards"].shape[0])}, EvalEnv(spec.gym_id))


def training_loop(config, data: dict, folder: Path, steps: int, chunk: int) -> list[float]:
    """One seed through the training loop (``mimoq_jax.training.train``), evaluation and
    checkpoints off, chunks of ``chunk`` updates; the updates/s of each status it reports
    (the chunk that compiles reports none)."""
    from mimoq_jax.algorithms import make_agent
    from mimoq_jax.run import RunFolder
    from mimoq_jax.training import LoopOptions, Reporter, train

    class Rates(Reporter):
        def __init__(self):
            self.rates: list[float] = []

        def status(self, status) -> None:
            if status.updates_per_s is not None:  # None: the chunk that compiled
                self.rates.append(status.updates_per_s)

    obs_dim, act_dim = data["observations"].shape[1], data["actions"].shape[1]
    agent = make_agent(config, obs_dim, act_dim)
    dataset = synthetic_dataset(data, obs_dim, act_dim)
    # One record per chunk, so no record window cuts a chunk short.
    opts = LoopOptions(seeds=1, steps=steps, eval_every=steps, eval_episodes=0,
                       checkpoint_every=0, status_seconds=0.0, chunk_steps=chunk,
                       record_every=chunk, resume=False)
    reporter = Rates()
    train(agent, dataset, [{}], opts, RunFolder(folder), reporter)
    return reporter.rates


def main(argv: Sequence[str]) -> None:
    def body() -> None:
        if len(argv) > 1:
            raise UserError(f"unexpected arguments {' '.join(argv[1:])}; every setting is "
                            "a --flag (--helpfull lists them)")
        from experiments.cli import check_output_file
        from experiments.benchmarking import run
        from experiments.benchmarking.plot import write_plot
        from experiments.benchmarking.report import format_report, to_jsonable
        from mimoq_jax.atomic import naming
        from mimoq_jax.strict_json import dumps
        settings = settings_from_flags()
        for name in ("json", "plot"):  # refused before the (long) measurements
            if getattr(FLAGS, name):
                check_output_file(name, getattr(FLAGS, name), make_folder=False)
        results = run(settings, train_loop=training_loop)
        print("\n" + format_report(results), flush=True)
        if FLAGS.json:
            with naming(FLAGS.json):
                Path(FLAGS.json).write_text(dumps(to_jsonable(results), indent=1) + "\n")
            print(f"wrote {FLAGS.json}")
        if FLAGS.plot:
            write_plot(results, FLAGS.plot)
            print(f"wrote {FLAGS.plot}")

    run_reporting(body, verbosity=FLAGS.verbosity)


if __name__ == "__main__":
    app.run(main, flags_parser=parse_flags_one_line)
