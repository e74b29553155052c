"""The results campaign: its rows and sets (the one place they are defined), the state of
each of its runs, and a runner that trains them one at a time and publishes their records.

A run is (row, set, seed index i). It trains in its own folder
``<runs>/<row>/<set>/seed<i>`` with ``experiments.train`` (which resumes from its
checkpoints), under ``taskset -c <core>`` on one XLA host device, its output appended to
``<runs>/logs/<row>-<set>-seed<i>.log``. When it ends with exit 0 its four record files
are copied to ``<results>/<row>/<set>/seed<i>/`` (a temporary folder, then one rename),
which is what makes it done; ``experiments.plot <results>`` makes the table and curves.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import json
import os
import shlex
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable, Iterator

from mimoq_jax import records
from mimoq_jax.checkpoint import CheckpointManager
from mimoq_jax.data import levels
from mimoq_jax.errors import UserError

# --------------------------------------------------------------------- the campaign

# Set name -> --env value: the kind picks each algorithm's per-dataset preset; the mixed
# sets (policy, noisy policy, random) are closest to D4RL's medium-replay. The file is
# ``<data_dir>/<set>.hdf5``.
SETS: dict[str, str] = {
    "hopper-trpo": "hopper-expert",
    "hopper-ppo": "hopper-medium-expert",
    "walker2d-trpo": "walker2d-medium",
    "halfcheetah-trpo": "halfcheetah-medium",
    "hopper-mixed": "hopper-medium-replay",
    "walker2d-mixed": "walker2d-medium-replay",
}

# Every run's settings besides its row's: 2 x 256 nets everywhere (what the CPU can afford
# at 100k steps; the table states the size). The protocol (DESIGN §6): an evaluation of
# 10 episodes every 5k steps, so the last 50k steps hold ten of them, whose mean is the
# run's score; one final evaluation swings by 50+ points on these sets.
COMMON_FLAGS: tuple[str, ...] = (
    "--hidden=256,256", "--actor_hidden=256,256", "--batch_size=256")
EVAL_EVERY = 5_000
SCORE_WINDOW = 50_000  # the score: the mean of the evaluations in the last 50k steps
RUN_FLAGS: tuple[str, ...] = (
    f"--eval_every={EVAL_EVERY}", "--eval_episodes=10", "--checkpoint_every=10000",
    "--status_seconds=60")
# A pinned run (``--core=N``, for two runners sharing the machine, one per core) sees one
# XLA host device. Unpinned (the default: one runner) a run uses every free core, as a
# train started by hand does: pinned to one core of two, a run also loses the core it
# could borrow, and it shares its core with whatever else the scheduler puts there.
ENVIRONMENT = {"XLA_FLAGS": "--xla_force_host_platform_device_count=1"}
UNPINNED = -1
# Seeds per run of a row: three on the mixed sets (where the methods are told apart),
# two on the single-policy sets.
MIXED_SEEDS, SINGLE_SEEDS = 3, 2


@dataclasses.dataclass(frozen=True)
class Row:
    """One line of the table: an algorithm with its extra train flags, on some sets.

    ``seeds``: 0 gives ``MIXED_SEEDS`` on a mixed set and ``SINGLE_SEEDS`` elsewhere.
    ``stage``: where its runs sit in the queue (``STAGES``)."""

    name: str
    flags: tuple[str, ...]
    sets: tuple[str, ...]
    seeds: int
    steps: int
    stage: str = "baseline"

    def seeds_on(self, set_name: str) -> int:
        if self.seeds:
            return self.seeds
        return MIXED_SEEDS if set_name in MIXED else SINGLE_SEEDS


ALL_SETS = tuple(SETS)
MIXED = ("hopper-mixed", "walker2d-mixed")
MIXED_AND_CHEETAH = (*MIXED, "halfcheetah-trpo")

# The queue's order, by (stage, set): every baseline on the mixed sets first (they do not
# wait for MIMO-Q's settings), then the MIMO-Q rows there, then every row on the
# single-policy sets, then PBRL (11x MIMO-Q's cost per step on this CPU) at what fits.
STAGES = ("baseline", "mimoq", "costly")


def queue_phase(row: Row, set_name: str) -> int:
    """The run's place in the queue: 0 baselines on mixed sets, 1 MIMO-Q rows on mixed
    sets, 2 the single-policy sets, 3 the costly rows."""
    if row.stage == "costly":
        return 3
    if set_name not in MIXED:
        return 2
    return 0 if row.stage == "baseline" else 1


# Within a phase, rows in this order: the cheap baselines first so the table has its
# reference numbers early, the K = 10 ensembles (70 ms per update here) after them. cql
# and pbrl get a reduced budget (their cost per step is 4x and 11x MIMO-Q's on this CPU);
# the table says so.
ROWS: tuple[Row, ...] = (
    Row("bc", ("--algo=bc",), ALL_SETS, 0, 100_000),
    Row("td3_bc", ("--algo=td3_bc",), ALL_SETS, 0, 100_000),
    Row("rebrac", ("--algo=rebrac",), MIXED, 0, 100_000),
    Row("iql", ("--algo=iql",), ALL_SETS, 0, 100_000),
    Row("cql", ("--algo=cql",), MIXED, 0, 50_000),
    Row("sac_n", ("--algo=sac_n", "--K=10"), MIXED_AND_CHEETAH, 0, 100_000),
    Row("edac", ("--algo=edac", "--K=10"), MIXED_AND_CHEETAH, 0, 100_000),
    Row("mimoq", (), ALL_SETS, 0, 100_000, "mimoq"),  # as the README recommends it
    Row("mimoq_k1", ("--K=1",), (*MIXED, "walker2d-trpo"), 0, 100_000, "mimoq"),
    # The default until 2026-12-24 on the mixed sets (K = 10 there; K = 5 since): the same
    # setting at the paper's K, beside the default.
    Row("mimoq_k10", ("--K=10",), MIXED, 0, 100_000, "mimoq"),
    Row("mimoq_paper", ("--preset=paper",), MIXED_AND_CHEETAH, 0, 100_000, "mimoq"),
    # The default until 2026-12-22, kept at one seed per mixed set beside the new default.
    Row("mimoq_paper_ln", ("--preset=paper_ln",), MIXED, 1, 100_000, "mimoq"),
    Row("pbrl", ("--algo=pbrl",), MIXED, 0, 20_000, "costly"),
)
ROW_BY_NAME = {r.name: r for r in ROWS}

# What the recommended setting must show (the stability goals), as the table checks them:
# on every set, its score (the last-50k mean over its seeds) against each bar row's on the
# same set, ">" above or ">=" at least; "data" is the data's own level (a mixed set's best
# part). Judged once both rows have every seed the queue gives them.
VERDICT_ROW = "mimoq"
VERDICT_BARS: tuple[tuple[str, str], ...] = (
    ("bc", ">"), ("td3_bc", ">="), ("mimoq_k1", ">"), ("data", ">="))
assert all(s in SETS for r in ROWS for s in r.sets), "a row names an unknown set"
assert all(r.stage in STAGES for r in ROWS), "a row names an unknown stage"
assert all(bar == "data" or bar in ROW_BY_NAME for bar, _ in VERDICT_BARS)

# The paper's Table-2 protocol on D4RL files a user has (found by --env in
# $D4RL_DATASET_DIR or ~/.d4rl/datasets): MIMO-Q in the paper's form on the 15 MuJoCo
# datasets, 4 seeds in one process (vmapped on an accelerator), train's defaults for the
# rest (3M steps, 10 evaluation episodes every 50k, 3 x 256 nets).
TABLE2_SETS: dict[str, str] = {f"{env}-{kind}": f"{env}-{kind}"
                               for env in ("halfcheetah", "hopper", "walker2d")
                               for kind in ("random", "medium", "medium-replay",
                                            "medium-expert", "expert")}
TABLE2_ROWS: tuple[Row, ...] = (
    Row("mimoq_paper", ("--preset=paper",), tuple(TABLE2_SETS), 4, 3_000_000),)


@dataclasses.dataclass(frozen=True)
class Layout:
    """Where the campaign's files are, relative to the repository root (the cwd)."""

    runs: Path = Path("runs/campaign")
    results: Path = Path("results/campaign")
    data_dir: str = "../shared/data"
    # An accelerator: each (row, set) is ONE process holding all its seeds (vmapped), not
    # pinned to a core; ``seeds`` / ``steps`` (0: the row's own) override every row's.
    vmapped: bool = False
    seeds: int = 0
    steps: int = 0
    # The Table-2 protocol: no --dataset, train finds the D4RL file by --env.
    table2: bool = False

    def data_file(self, set_name: str) -> str:
        return f"{self.data_dir.rstrip('/')}/{set_name}.hdf5"

    @property
    def sets(self) -> dict[str, str]:
        return TABLE2_SETS if self.table2 else SETS

    def budget(self, row: Row) -> Row:
        """``row`` with this layout's seeds / steps overrides."""
        return dataclasses.replace(row, seeds=self.seeds or row.seeds,
                                   steps=self.steps or row.steps)


@dataclasses.dataclass(frozen=True)
class Run:
    """One run of the queue."""

    row: Row
    set_name: str
    seed: int | None  # None: all the row's seeds in one process

    @property
    def part(self) -> str:
        return (f"seed{self.seed}" if self.seed is not None
                else f"seeds{self.row.seeds_on(self.set_name)}")

    @property
    def key(self) -> str:
        return f"{self.row.name}/{self.set_name}/{self.part}"

    def folder(self, layout: Layout) -> Path:
        return layout.runs / self.row.name / self.set_name / self.part

    def published(self, layout: Layout) -> Path:
        return layout.results / self.row.name / self.set_name / self.part

    def log(self, layout: Layout) -> Path:
        return layout.runs / "logs" / f"{self.row.name}-{self.set_name}-{self.part}.log"

    def lock(self, layout: Layout) -> Path:
        """The runner's claim on the run, beside its folder (train refuses a folder holding
        files it did not write)."""
        return layout.runs / self.row.name / self.set_name / f"{self.part}.campaign-lock"


def select_rows(names: list[str] | None, layout: Layout | None = None) -> list[Row]:
    """The rows named (all when none), in queue order, with the layout's budget; an unknown
    name is refused."""
    layout = layout or Layout()
    table = TABLE2_ROWS if layout.table2 else ROWS
    by_name = {r.name: r for r in table}
    unknown = [n for n in names or () if n not in by_name]
    if unknown:
        raise UserError(f"--rows: unknown row(s) {', '.join(unknown)}; rows: "
                        f"{', '.join(by_name)}")
    return [layout.budget(r) for r in table if not names or r.name in names]


def queue(rows: list[Row], layout: Layout | None = None) -> list[Run]:
    """The runs in the order they are taken: by ``queue_phase``; within a phase row by
    row, and within a row seed 0 on every set before seed 1, so each set has a first
    number early (one run per set when seeds are vmapped)."""
    if layout is not None and layout.vmapped:
        runs = [Run(row, s, None) for row in rows for s in row.sets]
    else:
        most = max((r.seeds_on(s) for r in rows for s in r.sets), default=0)
        runs = [Run(row, s, i) for row in rows for i in range(most) for s in row.sets
                if i < row.seeds_on(s)]
    return sorted(runs, key=lambda r: queue_phase(r.row, r.set_name))  # stable


def train_argv(run: Run, layout: Layout) -> list[str]:
    """The training command, exactly as the runs started by hand spell it (so they
    resume)."""
    data = [] if layout.table2 else [f"--dataset={layout.data_file(run.set_name)}"]
    seeds = (["--seeds=1", f"--seed={run.seed}"] if run.seed is not None
             else [f"--seeds={run.row.seeds_on(run.set_name)}", "--seed=0"])
    sizes = [] if layout.table2 else [*COMMON_FLAGS]
    intervals = [f"--steps={run.row.steps}"] + ([] if layout.table2 else [*RUN_FLAGS])
    return ["python", "-m", "experiments.train", f"--env={layout.sets[run.set_name]}",
            *data, *seeds, *sizes, *intervals, f"--out={run.folder(layout).as_posix()}",
            *run.row.flags]


def pinned(layout: Layout, core: int) -> bool:
    """Whether runs are pinned to ``core`` (never when vmapped, nor with ``UNPINNED``)."""
    return not layout.vmapped and core != UNPINNED


def shell_line(run: Run, layout: Layout, core: int) -> str:
    """The whole command as one shell line (what ``--dry_run`` prints)."""
    pin = "" if not pinned(layout, core) else (
        " ".join(f"{k}={v}" for k, v in ENVIRONMENT.items()) + f" taskset -c {core} ")
    return (f"{pin}{shlex.join(train_argv(run, layout))} "
            f">> {shlex.quote(run.log(layout).as_posix())} 2>&1")


def check_data(runs: list[Run], layout: Layout) -> None:
    """Refuse, naming it, the first data file a run needs that is not there."""
    for s in dict.fromkeys(r.set_name for r in runs if not layout.table2):
        if not Path(layout.data_file(s)).is_file():
            raise UserError(f"{layout.data_file(s)}: no such data file (--data_dir="
                            f"{layout.data_dir})")


# ------------------------------------------------------------------------ run states

DONE, RUNNING, FINISHED, PARTIAL, TODO = "done", "running", "finished", "partial", "todo"
STATES = (DONE, RUNNING, FINISHED, PARTIAL, TODO)


@dataclasses.dataclass(frozen=True)
class RunState:
    run: Run
    state: str
    step: int = 0  # the newest checkpoint (partial) or record (running)
    note: str = ""

    @property
    def steps_left(self) -> int:
        return 0 if self.state in (DONE, FINISHED) else max(self.run.row.steps - self.step, 0)


def _read_text(path: Path) -> str:
    try:
        return path.read_text()
    except OSError:
        return ""


def live_trainers() -> dict[Path, int]:
    """Resolved ``--out`` -> pid of every ``experiments.train`` process on this machine
    (Linux ``/proc``; {} elsewhere): runs started by hand hold no lock of ours."""
    found: dict[Path, int] = {}
    proc = Path("/proc")
    for entry in proc.iterdir() if proc.is_dir() else ():
        if not entry.name.isdigit():
            continue
        try:
            argv = (entry / "cmdline").read_bytes().split(b"\0")
            cwd = Path(os.readlink(entry / "cwd"))
        except OSError:
            continue
        args = [a.decode(errors="replace") for a in argv]
        if "experiments.train" not in args:
            continue
        for i, a in enumerate(args):
            out = a[len("--out="):] if a.startswith("--out=") else (
                args[i + 1] if a == "--out" and i + 1 < len(args) else None)
            if out:
                found[(cwd / out).resolve()] = int(entry.name)
    return found


def flock_holder(path: Path) -> int | None:
    """The pid holding a ``flock`` on ``path`` (train's own run-folder lock), from Linux's
    ``/proc/locks``; read there rather than probed, so that a probe can never make a
    starting run find its folder taken."""
    try:
        st = path.stat()
    except OSError:
        return None
    dev = f"{os.major(st.st_dev):02x}:{os.minor(st.st_dev):02x}:{st.st_ino}"
    for line in _read_text(Path("/proc/locks")).splitlines():
        fields = line.split()
        if len(fields) > 5 and fields[1] == "FLOCK" and fields[5] == dev:
            return int(fields[4])
    return None


def lock_holder(run: Run, layout: Layout) -> int | None:
    """The pid of another runner holding the run's campaign lock, if any (this process's
    own claim does not make the run busy to itself)."""
    pid = flock_holder(run.lock(layout))
    return pid if pid != os.getpid() else None


def newest_checkpoint(folder: Path) -> int:
    """The step of the run folder's newest checkpoint (0 when none)."""
    steps = CheckpointManager(folder / records.CHECKPOINT_DIR).steps()
    return steps[0] if steps else 0


def last_record_step(folder: Path) -> int:
    """The step of the newest training or evaluation record (0 when none). Quietly: a
    running trainer's last line may be half written."""
    return max((int(r["step"]) for name in (records.TRAIN_FILE, records.EVAL_FILE)
                for r in records.read_jsonl(folder / name, warn=False)), default=0)


def run_state(run: Run, layout: Layout, trainers: dict[Path, int]) -> RunState:
    """done: its records are published; running: a runner holds its lock, or a train
    process runs in (or holds the lock of) its folder; finished: its folder holds a
    summary not yet published; partial: it has checkpoints; todo: none of these."""
    folder = run.folder(layout)
    if (run.published(layout) / records.SUMMARY_FILE).is_file():
        return RunState(run, DONE, run.row.steps)
    pid = (trainers.get(folder.resolve()) or lock_holder(run, layout)
           # train's own folder lock, where the records module names one
           or flock_holder(folder / getattr(records, "LOCK_FILE", "lock")))
    if pid:
        return RunState(run, RUNNING, last_record_step(folder), f"pid {pid}")
    if (folder / records.SUMMARY_FILE).is_file():
        return RunState(run, FINISHED, run.row.steps, "trained; not yet published")
    step = newest_checkpoint(folder)
    if step:
        return RunState(run, PARTIAL, step, f"checkpoint at step {step:,}")
    return RunState(run, TODO, 0, "folder without checkpoints" if folder.is_dir() else "")


def states(runs: list[Run], layout: Layout) -> list[RunState]:
    trainers = live_trainers()
    return [run_state(r, layout, trainers) for r in runs]


# --------------------------------------------------------------------------- listing


def row_pace(all_states: list[RunState], layout: Layout) -> dict[str, float]:
    """Seconds of process wall time per gradient step of each row: the median over its done
    runs (their published training records) or, for a row with none done yet, over its
    runs begun (running or partial: their folder's records so far); per run its first
    lane's process time (the process's own, whatever lanes it held), evaluations included,
    over the steps those records reach. A row with no records is absent."""
    done: dict[str, list[float]] = {}
    begun: dict[str, list[float]] = {}
    for x in all_states:
        if x.state not in (DONE, RUNNING, PARTIAL):
            continue
        folder = x.run.published(layout) if x.state == DONE else x.run.folder(layout)
        train = records.read_jsonl(folder / records.TRAIN_FILE, warn=False)
        seconds = records.process_seconds(train, seed_index=0)
        steps = max((int(r["step"]) for r in train if r.get("seed_index", 0) == 0), default=0)
        if seconds > 0 and steps > 0:
            (done if x.state == DONE else begun).setdefault(x.run.row.name, []).append(
                seconds / steps)
    return {name: statistics.median(p) for name, p in {**begun, **done}.items()}


def time_left(all_states: list[RunState], pace: dict[str, float]) -> str:
    """The process hours left at each row's measured pace, and the runs of rows with
    nothing to time yet."""
    hours = sum(x.steps_left * pace[x.run.row.name] for x in all_states
                if x.run.row.name in pace) / 3600
    untimed = [x for x in all_states if x.steps_left and x.run.row.name not in pace]
    text = f"~{hours:,.1f} process-hours left at the pace each row's runs went"
    if untimed:
        names = ", ".join(dict.fromkeys(x.run.row.name for x in untimed))
        text += f", besides {len(untimed)} runs of rows not begun ({names})"
    return text


def totals(all_states: list[RunState], pace: dict[str, float] | None = None) -> str:
    """The runs per state and the gradient steps left; with ``pace`` (``row_pace``) the
    time left too."""
    counts = {s: sum(1 for x in all_states if x.state == s) for s in STATES}
    left = sum(x.steps_left for x in all_states)
    total = sum(x.run.row.steps for x in all_states)
    text = (f"{len(all_states)} runs: " + ", ".join(f"{n} {s}" for s, n in counts.items())
            + f"; {left:,} of {total:,} gradient steps left")
    return text if pace is None else f"{text}; {time_left(all_states, pace)}"


def list_text(all_states: list[RunState], pace: dict[str, float] | None = None) -> str:
    """One line per run, then the totals (with the time left, given ``pace``)."""
    lines = [f"{'row':<12} {'set':<17} {'seed':>4}  {'state':<9} note"]
    for x in all_states:
        note = x.note if x.state != RUNNING else f"{x.note}, at step {x.step:,}"
        seed = x.run.seed if x.run.seed is not None else "all"
        lines.append(f"{x.run.row.name:<12} {x.run.set_name:<17} {seed:>4}  "
                     f"{x.state:<9} {note}".rstrip())
    return "\n".join(lines + [totals(all_states, pace)])


def _cell(mine: list[RunState]) -> str:
    if not mine:
        return ""
    kinds = {x.state for x in mine}
    if len(kinds) == 1:
        return f"{mine[0].state} ×{len(mine)}"
    return ", ".join(f"s{x.run.seed if x.run.seed is not None else 'all'} {x.state}" for x in mine)


def list_markdown(all_states: list[RunState], pace: dict[str, float] | None = None) -> str:
    """Rows x sets, each cell its seeds' states; then the totals (with the time left, given
    ``pace``)."""
    sets = list(dict.fromkeys(x.run.set_name for x in all_states))
    rows = list(dict.fromkeys(x.run.row for x in all_states))
    lines = ["| row | flags | steps | " + " | ".join(sets) + " |",
             "| --- | --- | ---: |" + " --- |" * len(sets)]
    for row in rows:
        flags = " ".join(row.flags) or "(README defaults)"
        cells = [_cell([x for x in all_states if x.run.row == row and x.run.set_name == s])
                 for s in sets]
        lines.append(f"| {row.name} | `{flags}` | {row.steps // 1000}k | "
                     + " | ".join(cells) + " |")
    return "\n".join(lines + ["", totals(all_states, pace)])


# ----------------------------------------------------------------------- publishing


def publish(run: Run, layout: Layout) -> Path:
    """Copy the run's record files (never checkpoints) to its results folder: into a
    hidden temporary folder first, then one rename, so a reader never sees half a run."""
    src, dest = run.folder(layout), run.published(layout)
    required = (records.CONFIG_FILE, records.EVAL_FILE, records.SUMMARY_FILE)
    missing = [n for n in required if not (src / n).is_file()]
    if missing:
        raise UserError(f"{src}: no {', '.join(missing)}; not a finished run folder")
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.parent / f".{dest.name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        for name in (*required, records.TRAIN_FILE):
            if (src / name).is_file():
                shutil.copy2(src / name, tmp / name)
        if dest.exists():  # an earlier copy without a summary: replaced whole
            old = dest.parent / f".{dest.name}.old-{os.getpid()}"
            os.replace(dest, old)
            shutil.rmtree(old)
        os.replace(tmp, dest)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    store_data_level(dest, layout)
    return dest


def store_data_level(published: Path, layout: Layout) -> Path | None:
    """Keep the data's own level beside the records, for tables made where the data is
    not (a fresh clone has no ../shared/data)."""
    folder_level = levels.run_data_level(published)
    if folder_level is None:
        return None
    return levels.save_data_level(layout.results, folder_level)


# -------------------------------------------------------------------------- running


@contextlib.contextmanager
def claimed(run: Run, layout: Layout) -> Iterator[bool]:
    """Hold the run's campaign lock (True), or find another runner holding it (False). A
    ``flock``: the kernel drops it however its runner ends, so none outlives a killed
    runner and no stale lock has to be taken over. The file stays; its text (pid, host,
    time) is for people."""
    path = run.lock(layout)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            mine = False
        else:
            mine = True
            f.truncate(0)
            json.dump({"pid": os.getpid(), "host": socket.gethostname(),
                       "since": time.strftime("%Y-%m-%d %H:%M:%S")}, f)
            f.flush()
        try:
            yield mine
        finally:
            if mine:
                fcntl.flock(f, fcntl.LOCK_UN)


Launch = Callable[[Run, Layout, int], int]


def launch_train(run: Run, layout: Layout, core: int) -> int:
    """Train the run in a child process; its exit status. A stop (Ctrl-C, SIGTERM as a
    KeyboardInterrupt) is passed on as SIGTERM, which makes train checkpoint and exit."""
    if pinned(layout, core) and shutil.which("taskset") is None:
        raise UserError("taskset: not found (util-linux); the campaign pins each run to "
                        "one core (--vmapped runs unpinned)")
    log = run.log(layout)
    log.parent.mkdir(parents=True, exist_ok=True)
    pin = ["taskset", "-c", str(core)] if pinned(layout, core) else []
    argv = [*pin, sys.executable, *train_argv(run, layout)[1:]]
    with open(log, "a") as f:
        f.write(f"# {time.strftime('%Y-%m-%d %H:%M:%S')} campaign: "
                f"{shell_line(run, layout, core)}\n")
        f.flush()
        child = subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT,
                                 env={**os.environ,
                                      **(ENVIRONMENT if pinned(layout, core) else {})})
        try:
            return child.wait()
        except KeyboardInterrupt:
            child.send_signal(signal.SIGTERM)
            child.wait()
            raise


@dataclasses.dataclass
class Outcome:
    trained: list[str] = dataclasses.field(default_factory=list)
    published: list[str] = dataclasses.field(default_factory=list)
    failed: list[str] = dataclasses.field(default_factory=list)


def run_queue(runs: list[Run], layout: Layout, core: int, max_runs: int = 0,
              launch: Launch = launch_train, log: Callable[[str], None] = print) -> Outcome:
    """Train the runs not done, in order, one at a time, skipping one that runs elsewhere;
    publish each that ends with exit 0 (or had finished unpublished). ``max_runs`` (0: no
    limit) counts trainings. After a failed run the rest of its row waits for the next
    invocation: the same cause (an unknown flag, a missing file) would fail them all."""
    out = Outcome()
    failed_rows: set[str] = set()
    for run in runs:
        if max_runs and len(out.trained) >= max_runs:
            break
        if run.row.name in failed_rows:
            continue
        with claimed(run, layout) as mine:
            if not mine:
                continue
            # Looked at only now, under the lock: another runner may have just finished it.
            state = run_state(run, layout, live_trainers())
            if state.state in (DONE, RUNNING):
                continue
            if state.state != FINISHED:
                log(f"{run.key}: training ({state.state}{', ' + state.note if state.note else ''});"
                    f" log {run.log(layout)}")
                code = launch(run, layout, core)
                out.trained.append(run.key)
                if code != 0:
                    log(f"{run.key}: train exited {code}; see {run.log(layout)}; the rest "
                        f"of row {run.row.name} waits for the next --run")
                    out.failed.append(run.key)
                    failed_rows.add(run.row.name)
                    continue
            dest = publish(run, layout)
            out.published.append(run.key)
            log(f"{run.key}: published {dest}")
    return out


def dry_run_lines(all_states: list[RunState], layout: Layout, core: int,
                  max_runs: int = 0) -> list[str]:
    """What ``run_queue`` would do now, one line per run: the shell line, or the copy."""
    lines, trained = [], 0
    for x in all_states:
        if max_runs and trained >= max_runs:
            break
        if x.state in (DONE, RUNNING):
            continue
        if x.state == FINISHED:
            lines.append(f"# publish {x.run.folder(layout)} -> {x.run.published(layout)}")
            continue
        trained += 1
        lines.append(shell_line(x.run, layout, core))
    return lines
