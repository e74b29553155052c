"""The results campaign: every (row, set, seed) run at its budget, listed and run.

    python -m experiments.campaign --list [--markdown]      # every run and its state
    python -m experiments.campaign --run --max_runs=2          # unpinned: one runner
    python -m experiments.campaign --run --core=1              # pinned: one of two runners
    python -m experiments.campaign --run --rows=mimoq,edac --dry_run
    python -m experiments.plot results/campaign --out=docs/campaign   # table and curves
    python -m experiments.campaign --run --vmapped --seeds=4 --steps=1000000 \
        --runs_dir=runs/campaign-gpu --results_dir=results/campaign-gpu   # on a GPU
    python -m experiments.campaign --run --table2        # the paper's Table 2 on D4RL files

Rows, sets, seeds and budgets are ``experiments.campaign_queue.ROWS`` / ``SETS``. A run
trains in ``runs/campaign/<row>/<set>/seed<i>`` (resumed from its checkpoints when started
again) and, when it ends with exit 0, its records are published to
``results/campaign/<row>/<set>/seed<i>/``: that makes it done. A run that another runner,
or a train started by hand, is running is skipped, so two runners (``--core=0``,
``--core=1``) can share the queue; stopping a runner (Ctrl-C, SIGTERM) stops its run with a
checkpoint, and starting it again continues.
"""

from __future__ import annotations

import os
import signal
import sys
from pathlib import Path

from absl import app, flags

from experiments import campaign_queue as cq
from experiments.cli import parse_flags_one_line, run_reporting
from mimoq_jax.errors import UserError

FLAGS = flags.FLAGS

flags.DEFINE_bool("list", False, "print every run with its state (done, running, finished, "
                  "partial, todo) and the totals")
flags.DEFINE_bool("markdown", False, "with --list: rows x sets as a markdown table")
flags.DEFINE_bool("run", False, "train the next runs that are not done, one at a time, and "
                  "publish each that ends well")
flags.DEFINE_bool("dry_run", False, "print the commands --run would execute, run nothing")
flags.DEFINE_integer("max_runs", 0, "with --run: stop after this many trainings (0: all)")
flags.DEFINE_list("rows", None, f"rows to take, default all: {', '.join(cq.ROW_BY_NAME)}")
flags.DEFINE_list("sets", None, "sets to take, default each row's own (e.g. the mixed "
                  "sets first: --sets=hopper-mixed,walker2d-mixed)")
flags.DEFINE_integer("core", cq.UNPINNED, "CPU core the runs are pinned to (taskset -c, "
                     "one XLA host device), for two runners sharing the machine; "
                     f"{cq.UNPINNED}: unpinned, every free core (one runner)")
flags.DEFINE_string("data_dir", cq.Layout.data_dir, "folder holding <set>.hdf5")
flags.DEFINE_string("runs_dir", str(cq.Layout.runs), "folder of the run folders and logs")
flags.DEFINE_string("results_dir", str(cq.Layout.results), "folder the records are "
                    "published to")
flags.DEFINE_bool("vmapped", False, "an accelerator: each (row, set) is one process with "
                  "all its seeds vmapped, not pinned to a core (e.g. with --steps=1000000 "
                  "--seeds=4 --runs_dir=runs/campaign-gpu --results_dir=results/campaign-gpu)")
flags.DEFINE_bool("table2", False, "the paper's Table-2 protocol instead of the campaign: "
                  "MIMO-Q --preset=paper on the 15 D4RL MuJoCo datasets (found by --env in "
                  "$D4RL_DATASET_DIR or ~/.d4rl/datasets), 4 vmapped seeds, 3M steps; "
                  "implies --vmapped")
flags.DEFINE_integer("seeds", 0, "seeds of every row (0: each row's own)")
flags.DEFINE_integer("steps", 0, "gradient steps of every row (0: each row's own)")


def layout() -> cq.Layout:
    for name in ("seeds", "steps"):
        if FLAGS[name].value < 0:
            raise UserError(f"--{name} must be >= 0, got {FLAGS[name].value}")
    return cq.Layout(Path(FLAGS.runs_dir), Path(FLAGS.results_dir), FLAGS.data_dir,
                     vmapped=FLAGS.vmapped or FLAGS.table2, seeds=FLAGS.seeds,
                     steps=FLAGS.steps, table2=FLAGS.table2)


def check_core(core: int) -> None:
    """Refuse a core this process may not run on (``taskset`` would fail in the run's
    log only), naming the ones it may; unpinned is always allowed."""
    allowed = sorted(os.sched_getaffinity(0))
    if core != cq.UNPINNED and core not in allowed:
        raise UserError(f"--core={core}: not a core this process may run on (allowed: "
                        f"{', '.join(map(str, allowed))}); the runs are pinned to it")


def main(argv: list[str]) -> None:
    def body() -> None:
        if len(argv) > 1:
            raise UserError(f"unexpected argument {argv[1]!r}; see --help")
        if sum((FLAGS.list, FLAGS.run or FLAGS.dry_run)) != 1:
            raise UserError("give one of --list, --run, --dry_run")
        if FLAGS.max_runs < 0:
            raise UserError(f"--max_runs must be >= 0, got {FLAGS.max_runs}")
        if FLAGS.run and not (FLAGS.vmapped or FLAGS.table2):
            check_core(FLAGS.core)  # before the data is looked at: the first thing wrong
        where = layout()
        runs = cq.queue(cq.select_rows(FLAGS.rows, where), where)
        if FLAGS.sets:
            unknown = sorted(set(FLAGS.sets) - set(where.sets))
            if unknown:
                raise UserError(f"--sets: unknown set(s) {', '.join(unknown)}; sets: "
                                f"{', '.join(where.sets)}")
            runs = [r for r in runs if r.set_name in FLAGS.sets]
        states = cq.states(runs, where)
        if FLAGS.list:
            pace = cq.row_pace(states, where)
            print(cq.list_markdown(states, pace) if FLAGS.markdown
                  else cq.list_text(states, pace))
            return
        cq.check_data([x.run for x in states if x.state not in (cq.DONE, cq.FINISHED)],
                      where)
        if FLAGS.dry_run:
            print("\n".join(cq.dry_run_lines(states, where, FLAGS.core, FLAGS.max_runs))
                  or "nothing to run")
            return
        outcome = cq.run_queue(runs, where, FLAGS.core, FLAGS.max_runs)
        print(f"trained {len(outcome.trained)}, published {len(outcome.published)}, "
              f"failed {len(outcome.failed)}")
        after = cq.states(runs, where)
        print(cq.totals(after, cq.row_pace(after, where)))
        if outcome.failed:
            raise UserError(f"failed: {', '.join(outcome.failed)}")

    # SIGTERM stops like Ctrl-C: the run in progress is asked to checkpoint and exit.
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    run_reporting(body, verbosity=FLAGS.verbosity,
                  interrupted="interrupted: the run in progress checkpointed; --run again "
                              "continues")


if __name__ == "__main__":
    app.run(main, argv=sys.argv, flags_parser=parse_flags_one_line)
