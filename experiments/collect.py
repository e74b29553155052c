"""Make the five D4RL-style datasets of one MuJoCo env by training online SAC on it.

    python -m experiments.collect --env=hopper --size=200000

No D4RL download works on this machine, so the project makes its own data, following
D4RL's protocol on Gymnasium v5 (random / medium / medium-replay / medium-expert / expert;
see `mimoq_jax.collection.datasets`). Files go to ``--out`` (default the project's own
folder, ``$MIMOQ_DATASET_DIR`` else ``~/.cache/mimoq-jax/datasets``) as
``hopper-medium-collected-v5.hdf5`` etc., never under D4RL's names or into D4RL's cache, and
never over a file collect did not write. ``experiments.train --env=hopper-medium
--source=collected`` trains on them.

The SAC state, its policy snapshots and the replay buffer are checkpointed in
``--work_dir``: re-running the same command continues where the last checkpoint left it
and keeps dataset files this same run already wrote.

Cost on the project's 2-core CPU machine (measured, shared with other jobs): SAC with
256x256 nets runs at about 100-200 updates/s, so the default --train_steps=300000 (where
SAC usually reaches a Hopper return of 2000-3000) takes 30-50 minutes; rollouts for the
datasets run at about 4000 env steps/s.
"""

from __future__ import annotations

import signal
import sys
from pathlib import Path

from absl import app, flags

from experiments.cli import configure_cpu_compiles, parse_flags_one_line, run_reporting

configure_cpu_compiles()

from mimoq_jax.checkpoint import CheckpointError  # noqa: E402 - flags before JAX starts
from mimoq_jax.chunks import StopRequest
from mimoq_jax.collection import CollectOptions, run_collection
from mimoq_jax.collection.sac import CollectInterrupted
from mimoq_jax.collection.datasets import DatasetRow
from mimoq_jax.data import DATASETS, ENVS
from mimoq_jax.errors import UserError

FLAGS = flags.FLAGS
_DEFAULTS = CollectOptions(env="hopper")


def define_flags() -> None:
    """Declared only when run as a program: the tests import this module beside other
    programs that declare flags of the same names (--hidden, --seed)."""
    d = _DEFAULTS
    flags.DEFINE_enum("env", None, list(ENVS), "MuJoCo env whose five datasets to make")
    flags.DEFINE_integer("size", d.size, "transitions per dataset (as D4RL); medium-expert "
                         "holds 2x, medium-replay the buffer up to the medium policy (at most "
                         "--size, its most recent rows)")
    flags.DEFINE_integer("train_steps", d.train_steps, "SAC env steps; after --warmup, one "
                         "gradient update per env step (x --utd)")
    flags.DEFINE_integer("seed", d.seed, "seed of the SAC run, the envs and the rollouts")
    flags.DEFINE_string("out", None, "dataset folder; default $MIMOQ_DATASET_DIR, else "
                        "~/.cache/mimoq-jax/datasets")
    flags.DEFINE_string("work_dir", None, "SAC checkpoint (state, snapshots, replay buffer); "
                        "default <out>/collect-<env>-s<seed>")
    flags.DEFINE_bool("resume", d.resume, "continue from the checkpoint in --work_dir and "
                      "keep dataset files this run already wrote (--noresume: start over)")
    flags.DEFINE_integer("stop_after", None, "stop training at this many env steps: "
                         "checkpoint and exit without datasets (re-run to continue)")
    # --- SAC
    flags.DEFINE_integer("num_envs", d.num_envs, "training envs stepped together; "
                         "num_envs * utd updates per batched step")
    flags.DEFINE_integer("utd", d.utd, "gradient updates per env step")
    flags.DEFINE_integer("warmup", d.warmup, "env steps of uniformly random actions before "
                         "the first update")
    flags.DEFINE_list("hidden", [str(h) for h in d.hidden], "critic hidden sizes")
    flags.DEFINE_list("actor_hidden", None, "actor hidden sizes (default: --hidden)")
    flags.DEFINE_integer("batch_size", d.batch_size, "SAC mini-batch size")
    flags.DEFINE_float("lr", d.lr, "actor, critic and temperature learning rate (Adam)")
    flags.DEFINE_integer("policy_freq", d.policy_freq, "critic updates per actor + "
                         "temperature update")
    flags.DEFINE_float("gamma", d.gamma, "discount")
    flags.DEFINE_float("tau", d.tau, "Polyak rate of the target critic")
    # --- evaluation, snapshots, logging
    flags.DEFINE_integer("eval_every", d.eval_every, "env steps between evaluations; each "
                         "keeps a policy snapshot (the medium candidates)")
    flags.DEFINE_integer("eval_episodes", d.eval_episodes, "episodes per evaluation "
                         "(stochastic actions)")
    flags.DEFINE_integer("checkpoint_every", d.checkpoint_every, "env steps between "
                         "checkpoints")
    flags.DEFINE_integer("log_every", d.log_every, "env steps between progress lines")
    flags.DEFINE_integer("max_episode_steps", d.max_episode_steps, "time limit (D4RL: 1000, "
                         "stored as timeouts)")
    # --- datasets
    flags.DEFINE_float("medium_fraction", d.medium_fraction, "medium = the snapshot whose "
                       "evaluation return is closest to this fraction of the final one")
    flags.DEFINE_integer("collect_envs", d.collect_envs, "envs stepped together while "
                         "writing a dataset (one batched policy call per step)")


def _ints(name: str, values: list[str] | None) -> tuple[int, ...] | None:
    if values is None:
        return None
    try:
        return tuple(int(v) for v in values)
    except ValueError:
        raise UserError(f"--{name}: expected integers, got {values}") from None


def options_from_flags() -> CollectOptions:
    if FLAGS.env is None:
        raise UserError(f"--env is required (one of {', '.join(ENVS)})")
    return CollectOptions(
        env=FLAGS.env, size=FLAGS.size, train_steps=FLAGS.train_steps, seed=FLAGS.seed,
        resume=FLAGS.resume, stop_after=FLAGS.stop_after, num_envs=FLAGS.num_envs,
        utd=FLAGS.utd, warmup=FLAGS.warmup, hidden=_ints("hidden", FLAGS.hidden),
        actor_hidden=_ints("actor_hidden", FLAGS.actor_hidden), batch_size=FLAGS.batch_size,
        lr=FLAGS.lr, policy_freq=FLAGS.policy_freq, gamma=FLAGS.gamma, tau=FLAGS.tau,
        eval_every=FLAGS.eval_every, eval_episodes=FLAGS.eval_episodes,
        checkpoint_every=FLAGS.checkpoint_every, log_every=FLAGS.log_every,
        max_episode_steps=FLAGS.max_episode_steps, medium_fraction=FLAGS.medium_fraction,
        collect_envs=FLAGS.collect_envs,
        command="python -m experiments.collect " + " ".join(sys.argv[1:]))


def print_table(rows: list[DatasetRow], header: str) -> None:
    print(header)
    print(f"{'dataset':<28}{'transitions':>12}{'episodes':>10}{'return':>10}"
          f"{'normalised':>12}  policy step")
    for r in sorted(rows, key=lambda r: DATASETS.index(r.name.split("-", 1)[1])):
        step = r.policy_step
        step = "+".join(str(s) for s in step) if isinstance(step, list) else str(step)
        print(f"{r.name:<28}{r.rows:>12}{r.episodes:>10}{r.ret:>10.1f}{r.score:>12.1f}  {step}")


def log(line: str) -> None:
    print(line, flush=True)


def main(argv):
    del argv
    stop = StopRequest()
    # Ctrl-C and a scheduler's SIGTERM ask training to checkpoint at the next env step
    # and stop (and stop at once outside training); a second one only repeats the request.
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, frame: stop.request(signal.Signals(signum).name))

    def body() -> None:
        opts = options_from_flags()
        out = Path(FLAGS.out) if FLAGS.out else None
        work = Path(FLAGS.work_dir) if FLAGS.work_dir else None
        result = run_collection(opts, out, work, log, stop)
        if result.rows:
            print_table(result.rows, f"expert (step {result.expert_step}) evaluation return "
                        f"{result.expert_return:.1f}; medium target {result.medium_threshold:.1f},"
                        f" closest snapshot at step {result.medium_step} (evaluation return "
                        f"{result.medium_return:.1f})")
            print(f"train on them with: python -m experiments.train --env={opts.env}-medium "
                  f"--source=collected" + (f" (MIMOQ_DATASET_DIR={result.out})" if out else ""))

    def interrupted(e: KeyboardInterrupt) -> str:
        if isinstance(e, CollectInterrupted):
            return str(e)
        return "interrupted during start-up (nothing changed); re-run the same command"

    run_reporting(body, (UserError, CheckpointError, OSError), FLAGS.verbosity, interrupted)


if __name__ == "__main__":
    define_flags()
    app.run(main, flags_parser=parse_flags_one_line)
