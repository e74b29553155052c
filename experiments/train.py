"""Train offline on a D4RL-format dataset and evaluate in MuJoCo.

    python -m experiments.train                                   # the demo, minutes
    python -m experiments.train --env=hopper-medium --seeds=4     # the paper's protocol

Without ``--env`` this is the demo: the small dataset shipped in the package and a
demo-sized agent (``DEMO``) that trains and scores within minutes on a laptop CPU. With
``--env`` the defaults are the paper's protocol (3M gradient steps, 10 evaluation
episodes). Every ``mimoq_jax.config.Config`` field is a flag; ``--algo`` picks the
algorithm and its per-dataset preset. All seeds and every ``--sweep_<hparam>`` value train
side by side; ``--sweep_K`` runs one K after another in ``<out>/K<k>``. A run folder holds
``config.json``, ``metrics.jsonl`` (evaluations), ``train.jsonl`` (one record per agent
every ``--record_every`` steps), ``summary.json`` and checkpoints; the same command resumes
it, and a second process given the same folder is refused while the first runs.
``--distributed`` runs one command over many processes and hosts, each training its own
block of the agents (``mimoq_jax.distributed``; README, "Many machines").
"""

from __future__ import annotations

import contextlib
import itertools
import signal
import sys
from pathlib import Path

from absl import app, flags

from experiments import config_flags
from experiments.cli import (configure_cpu_compiles, configure_host_devices,
                             parse_flags_one_line, quiet_library_logs, run_reporting)

configure_host_devices()
configure_cpu_compiles()

FLAGS = flags.FLAGS

# ------------------------------------------------------------------ data (one place)
flags.DEFINE_string("env", None, "<env>-<dataset>, e.g. hopper-medium; default: the demo "
                    "(the shipped hopper-medium-replay sample, demo-sized agent)")
flags.DEFINE_string("dataset", None, "a D4RL-format hdf5 file; default: look --env up in "
                    "--source's store")
flags.DEFINE_enum("source", "d4rl", ["d4rl", "minari", "collected"], "where --env's data "
                  "comes from")
flags.DEFINE_bool("download", True, "download a dataset missing from the local store")
flags.DEFINE_string("eval_env", None, "evaluation env: v5, v2-v4 or a Gymnasium id "
                    "(default: the simulator the data was recorded in)")


def env_spec():
    """The EnvSpec of ``--env`` for ``--source`` (the demo dataset's when absent), read
    before any data is (Minari's names include ``<env>-simple``)."""
    from mimoq_jax.data.sources import dataset_spec
    return dataset_spec(FLAGS.env, "file" if FLAGS.dataset else FLAGS.source)


def load_dataset(spec):
    """The ``mimoq_jax.data.Dataset`` the data flags name (a DatasetError otherwise)."""
    from mimoq_jax.data import open_dataset
    return open_dataset(FLAGS.env, FLAGS.source, FLAGS.dataset, FLAGS.download,
                        FLAGS.eval_env)


# ------------------------------------------------------------------ the agent: Config
CONFIG_FLAGS = config_flags.define_config_flags()


def _sweepable_everywhere() -> list[str]:
    from mimoq_jax.algorithms import ALGORITHMS, sweepable
    return sorted({n for algo in ALGORITHMS for n in sweepable(algo)})


for _name in _sweepable_everywhere():
    flags.DEFINE_list(f"sweep_{_name}", None, f"{_name} values, vmapped with the seeds")
flags.DEFINE_list("sweep_K", None, "K values, one run after another (sub-folders K<k>)")
from mimoq_jax.config import DEFAULT_PRESET, VARIANTS  # noqa: E402 (after the XLA flags)

flags.DEFINE_string("preset", None, "named per-dataset settings of --algo: 'paper' (its "
                    "published method; for MIMO-Q the entropy bonus in the target and a fixed "
                    "beta) or a variant (MIMO-Q: "
                    + ", ".join(repr(n) for n in VARIANTS["mimoq"]) + "); default: "
                    + ", ".join(f"{a}: {p}" for a, p in DEFAULT_PRESET.items())
                    + ", else paper")
flags.DEFINE_bool("dry_run", False, "print the settings each run would use, then exit "
                  "(no data read, nothing written)")

# ------------------------------------------------------------------ the run
flags.DEFINE_integer("seeds", 1, "independently seeded agents trained side by side")
flags.DEFINE_integer("seed", 0, "base seed; agent i uses key split(PRNGKey(seed))[i]")
flags.DEFINE_integer("steps", 3_000_000, "gradient steps per agent (the paper's 3M)")
flags.DEFINE_integer("eval_every", 50_000, "steps between evaluations (and the last step)")
flags.DEFINE_integer("eval_episodes", 10, "evaluation episodes per agent")
flags.DEFINE_integer("max_episode_steps", 1000, "evaluation episode length limit")
flags.DEFINE_integer("checkpoint_every", 50_000, "steps between checkpoints (0: only at the "
                     "end and on Ctrl-C / SIGTERM)")
flags.DEFINE_integer("log_every", 0, "steps between status lines (0: every --status_seconds)")
flags.DEFINE_float("status_seconds", 15.0, "seconds between status lines")
flags.DEFINE_integer("record_every", 0, "steps between training records in train.jsonl, "
                     "each the means over those steps (0: a tenth of --eval_every, or of "
                     "--steps when shorter)")
flags.DEFINE_string("out", None, "run folder; default runs/<env>-<data>-<algo>-K<K>-s<seed>")
flags.DEFINE_bool("tensorboard", False, "also write the records as TensorBoard scalars "
                  "into <out>/tensorboard (needs tensorboardX)")
flags.DEFINE_bool("resume", True, "continue from the newest good checkpoint in --out")
flags.DEFINE_float("q_divergence", None, "|Q| above which an agent counts as diverged; "
                   "default 1e6 * max|r| / (1 - gamma)")

# ------------------------------------------------------------------ many processes
flags.DEFINE_bool("distributed", False, "one run over many processes and hosts "
                  "(jax.distributed): each process trains its own block of the agents")
flags.DEFINE_string("coordinator", None, "with --distributed: process 0's HOST:PORT "
                    "(default: from the SLURM or Open MPI environment)")
flags.DEFINE_integer("num_processes", None, "with --distributed: how many processes")
flags.DEFINE_integer("process_id", None, "with --distributed: this process's index, 0..N-1")
flags.DEFINE_integer("heartbeat_seconds", 30, "with --distributed: a process silent this "
                     "long counts as dead, and the others end naming it")
flags.DEFINE_float("join_seconds", 300.0, "with --distributed: how long a process waits for "
                   "the others to join before it gives up (jax's own limit is 300 s)")

# The demo: a K = 5, 2 x 128 agent on the shipped sample; these replace the defaults (a
# flag given still wins). Measured time and score: BUILD_NOTES.
DEMO = {"steps": 15_000, "eval_every": 2_500, "eval_episodes": 5, "checkpoint_every": 5_000}
DEMO_CONFIG = {"hidden_dims": (128, 128), "actor_hidden_dims": (128, 128)}
DEMO_MIMOQ = {"num_members": 5}  # MIMO-Q only: the other algorithms keep their published K
PAPER_COMMAND = "python -m experiments.train --env=hopper-medium-replay --preset=paper --seeds=4"


def is_demo() -> bool:
    return FLAGS.env is None and FLAGS.dataset is None


def run_setting(name: str):
    """A run flag's value; the demo's where the user left it alone."""
    if is_demo() and name in DEMO and not FLAGS[name].present:
        return DEMO[name]
    return FLAGS[name].value


def build_configs(spec) -> list:
    """One Config per ``--sweep_K`` value (one when not sweeping K)."""
    from mimoq_jax.config import LR_DECAY_ALGOS, method_preset, preset_for, preset_names
    from mimoq_jax.errors import UserError
    if FLAGS.sweep_K and FLAGS["K"].present:
        raise UserError("--K and --sweep_K: give one (--sweep_K runs each K in turn)")
    if FLAGS.preset and FLAGS.preset not in preset_names(FLAGS.algo):
        raise UserError(f"--preset={FLAGS.preset}: --algo={FLAGS.algo} has "
                        f"{', '.join(preset_names(FLAGS.algo))}")
    try:
        preset = preset_for(FLAGS.algo, spec.dataset, spec.env, FLAGS.preset)
    except ValueError:  # a dataset kind with no preset (e.g. Minari's "simple")
        preset = method_preset(FLAGS.algo, FLAGS.preset)
    demo = {**DEMO_CONFIG, **(DEMO_MIMOQ if FLAGS.algo == "mimoq" else {})} if is_demo() else {}
    # A learning-rate schedule over the run (IQL's actor) spans this run's --steps, unless
    # --lr_decay_steps is given.
    horizon = {"lr_decay_steps": run_setting("steps")} if FLAGS.algo in LR_DECAY_ALGOS else {}
    layers = [preset, demo, horizon]
    ks = (config_flags.parse_positive_ints("sweep_K", FLAGS.sweep_K)
          if FLAGS.sweep_K is not None else [None])
    return [config_flags.config_from_flags(
        FLAGS, CONFIG_FLAGS, *layers, *([{"num_members": k}] if k is not None else []))
        for k in ks]


def sweep_grid(own: tuple[str, ...]) -> list[dict[str, float]]:
    """The vmapped sweep values: one dict per grid point (``[{}]`` when not sweeping)."""
    from mimoq_jax.errors import UserError
    axes = {}
    for name in _sweepable_everywhere():
        values = FLAGS[f"sweep_{name}"].value
        if not values:
            continue
        if name not in own:
            raise UserError(f"--sweep_{name}: --algo={FLAGS.algo} has no {name} to sweep; "
                            f"sweepable: {', '.join(own)}")
        axes[name] = config_flags.parse_floats(f"sweep_{name}", values)
    return [dict(zip(axes, combo)) for combo in itertools.product(*axes.values())]


def loop_options():
    from mimoq_jax.errors import UserError
    from mimoq_jax.training import LoopOptions
    for name, low in (("seeds", 1), ("steps", 1), ("eval_every", 1), ("eval_episodes", 0),
                      ("checkpoint_every", 0), ("log_every", 0), ("record_every", 0),
                      ("max_episode_steps", 1)):
        if run_setting(name) < low:
            raise UserError(f"--{name} must be >= {low}, got {run_setting(name)}")
    return LoopOptions(
        seeds=FLAGS.seeds, seed=FLAGS.seed, steps=run_setting("steps"),
        eval_every=run_setting("eval_every"), eval_episodes=run_setting("eval_episodes"),
        max_episode_steps=FLAGS.max_episode_steps,
        checkpoint_every=run_setting("checkpoint_every"), log_every=FLAGS.log_every,
        status_seconds=FLAGS.status_seconds, record_every=FLAGS.record_every,
        resume=FLAGS.resume, q_divergence=FLAGS.q_divergence)


def flags_used(opts) -> dict:
    """This program's flags as the run used them, for ``config.json``: the demo's values
    where it sets them, the record interval a 0 stands for."""
    from mimoq_jax.training import record_interval
    used = {f.name: run_setting(f.name)
            for f in FLAGS.get_flags_for_module(sys.modules[__name__])}
    return {**used, "record_every": record_interval(opts)}


def print_dry_run(configs, grid, opts, spec) -> None:
    """One JSON line per run: the method in words and every Config field it would use."""
    import dataclasses
    import json
    from mimoq_jax.config import default_preset, method_summary
    for cfg in configs:
        print(json.dumps({"env": spec.name, "preset": FLAGS.preset or default_preset(cfg.algo),
                          "method": method_summary(cfg), "grid": grid, "seeds": opts.seeds,
                          "steps": opts.steps, "config": dataclasses.asdict(cfg)}),
              flush=True)


def join_processes(exits: contextlib.ExitStack):
    """This process's part of the run: with ``--distributed`` it joins the others through
    ``jax.distributed`` (and ``exits`` leaves them in order when the program ends);
    otherwise the one process that runs every agent."""
    from mimoq_jax import distributed
    from mimoq_jax.errors import UserError
    given = [FLAGS[n].value is not None for n in ("coordinator", "num_processes", "process_id")]
    if not FLAGS.distributed:
        if any(given):
            raise UserError("--coordinator, --num_processes and --process_id need --distributed")
        return distributed.ONE
    if any(given) and not all(given):
        raise UserError("--distributed: give all of --coordinator=HOST:PORT, --num_processes "
                        "and --process_id, or none of them (under SLURM or Open MPI)")
    for name in ("heartbeat_seconds", "join_seconds"):
        if not FLAGS[name].value > 0:
            raise UserError(f"--{name} must be > 0, got {FLAGS[name].value}")
    group = distributed.initialize(FLAGS.coordinator, FLAGS.num_processes, FLAGS.process_id,
                                   FLAGS.heartbeat_seconds, FLAGS.join_seconds,
                                   say=lambda text: print(text, file=sys.stderr, flush=True))
    return exits.enter_context(distributed.joined(group))


def main(argv):
    del argv
    quiet_library_logs()
    from mimoq_jax.chunks import StopRequest
    stop = StopRequest()
    # Ctrl-C and a scheduler's SIGTERM ask the loop to checkpoint and stop (and stop at
    # once during start-up); a second one only repeats the request, so it cannot cut a
    # checkpoint short.
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, frame: stop.request(signal.Signals(signum).name))
    current: dict[str, Path | None] = {"out": Path(FLAGS.out) if FLAGS.out else None}
    exits = contextlib.ExitStack()  # --distributed: how this process leaves the others

    def body() -> None:
        from experiments import train_report
        from mimoq_jax.algorithms import make_agent, sweepable
        from mimoq_jax.run import RunFolder, default_folder
        from mimoq_jax.training import notice_if_slow, train
        # Everything that can be refused is checked before any data is read or file written.
        opts, spec = loop_options(), env_spec()
        configs = [c for c in build_configs(spec)]
        grid = sweep_grid(sweepable(configs[0].algo))
        if FLAGS.dry_run:
            print_dry_run(configs, grid, opts, spec)
            return
        procs = join_processes(exits)
        if FLAGS.out:
            RunFolder(FLAGS.out, process=procs.index).check_usable()
        reporter = (train_report.PrintReporter(demo=is_demo(), paper_command=PAPER_COMMAND,
                                               tensorboard=FLAGS.tensorboard) if procs.leader
                    else train_report.FollowerReporter(procs.index, FLAGS.tensorboard))
        reporter.start(opts)
        with notice_if_slow(reporter.message, "reading the data ...", opts.notice_seconds):
            dataset = load_dataset(spec)
        base_out = Path(FLAGS.out) if FLAGS.out else default_folder(dataset, configs[0], FLAGS.seed)
        outs = [base_out / f"K{cfg.num_members}" if FLAGS.sweep_K else base_out
                for cfg in configs]
        for out in outs:  # refused before the first trains, not after
            RunFolder(out, process=procs.index).check_usable()
        flag_values = flags_used(opts)
        for cfg, out in zip(configs, outs):
            current["out"] = out
            agent = make_agent(cfg, dataset.spec.obs_dim, dataset.spec.act_dim, dataset.data)
            reporter.describe(cfg, grid, opts, dataset, out)
            summary = train(agent, dataset, grid, opts, RunFolder(out, process=procs.index),
                            reporter, stop, flag_values, processes=procs)
            reporter.final(summary, dataset, out)

    def interrupted(e: KeyboardInterrupt) -> str:
        from experiments.train_report import interrupted_message
        return interrupted_message(e, current["out"])

    def in_processes() -> None:
        with exits:
            body()

    run_reporting(in_processes, verbosity=FLAGS.verbosity, hard_exit_on_interrupt=True,
                  interrupted=interrupted)


if __name__ == "__main__":
    argv = config_flags.accept_no_underscore(
        sys.argv, config_flags.bool_flag_names(CONFIG_FLAGS))
    app.run(main, argv=argv, flags_parser=parse_flags_one_line)
