"""The fault probe: bad inputs and faults given to the programs as a user would, each with
the outcome it must have -- refused in one line with exit status 2, or run with a warning
line that ``config.json`` records, or stopped with a line saying what was saved. The
table ``CASES`` is BUILD_NOTES' reliability table (the ids are its first column; a test
below checks that the two list the same cases).

The cases that need no signal run in one subprocess that runs the programs' ``main`` one
after another (the tests' shared driver, ``tests.programs.run_programs``), in two stages
around the damage done to run folders between them; the cases with a signal, a peer that never comes or a file-size limit each run as
their own program, side by side. Tiny settings throughout, still minutes on two shared
cores: slow.
"""

from __future__ import annotations

import json
import os
import re
import resource
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import h5py
import pytest

from mimoq_jax import records
from mimoq_jax.collection.sac import checkpoint_step
from mimoq_jax.data import write_d4rl
from tests.conftest import REPO, TINY
from tests.programs import run_programs
from tests.random_data import random_action_dataset

pytestmark = pytest.mark.slow

# id -> (what is given or done, the outcome: "refused" (exit 2, the one stderr line
# matches), "warned" (exit 0, a line matches, config.json's warnings has it), "stopped"
# (exit 130, the line matches), "resumed" (exit 0, the line matches, nothing lost)).
CASES: dict[str, tuple[str, str, str]] = {
    "no-peer": ("--distributed, process 0 of 2, the other never starts (--join_seconds=5)",
                "refused", r"--distributed: 1 other process\(es\) did not join at "
                r"127\.0\.0\.1:\d+ \(this is process 0 of 2\) within 5 s"),
    "no-peer-signal": ("--distributed, no peer, SIGTERM while waiting", "stopped",
                       r"^interrupted: no checkpoint yet"),
    "sweep-K-zero": ("--sweep_K=0,2", "refused", r"--sweep_K: every value must be >= 1"),
    "beta-nan": ("--beta=nan", "refused", r"--beta=nan: expected a finite number"),
    "critic-lr-nan": ("--critic_lr=nan", "refused",
                      r"--critic_lr=nan: expected a finite number"),
    "sweep-nan": ("--sweep_beta=nan,1", "refused",
                  r"--sweep_beta: expected comma-separated finite numbers"),
    "collect-sigterm": ("collect, SIGTERM during training", "stopped",
                        r"^interrupted \(SIGTERM\) at env step (\d+): SAC checkpoint written"),
    "checkpoints-unreadable": ("both checkpoints of a run overwritten, same command",
                               "refused", r"no checkpoint in \S+ can be read \(\S+"
                               r"ckpt_0000000020\.npz: .*ckpt_0000000010\.npz: .*--noresume"),
    "torn-record": ("last line of metrics.jsonl cut in half, same command to more steps",
                    "resumed", r"metrics\.jsonl: the records of step 40 were cut short or "
                    r"missing; written back from the checkpoint"),
    "coordinator-no-port": ("--coordinator=notahost", "refused",
                            r"--coordinator=notahost: expected HOST:PORT"),
    "benchmark-repeats-0": ("benchmark --repeats=0", "refused",
                            r"--repeats must be >= 1, got 0"),
    "rewards-strings": ("a dataset whose rewards are strings", "refused",
                        r"strings\.hdf5: 'rewards' is stored as \|S8 \(byte strings\), "
                        r"expected float32 numbers"),
    "bad-port": ("--coordinator=localhost:99999", "refused",
                 r"--coordinator=localhost:99999: expected HOST:PORT with a port in 1\.\.65535"),
    "port-in-use": ("--coordinator on a port another program listens on", "refused",
                    r"port \d+ is in use"),
    "benchmark-no-sections": ("benchmark --sections=", "refused", r"--sections: empty"),
    "benchmark-json-missing-dir": ("benchmark --json=<missing folder>/b.json", "refused",
                                   r"--json=\S+/b\.json: folder \S+ does not exist"),
    "campaign-core": ("campaign --run --core=99", "refused",
                      r"--core=99: not a core this process may run on \(allowed: "),
    "disk-full": ("a file-size limit hit while writing the run (RLIMIT_FSIZE)", "refused",
                  r"^error: \S+/(config\.json|metrics\.jsonl|train\.jsonl|summary\.json|"
                  r"checkpoints/ckpt_\d+\.npz): File too large$"),
    "one-row": ("a dataset of 1 transition", "warned",
                r"the dataset holds 1 transition, fewer than one batch \(32\)"),
    "actions-out-of-range": ("actions 5x outside [-1, 1]", "warned",
                             r"actions outside \[-1, 1\] in \d+ of \d+ rows"),
    "steps-lowered": ("--steps below the step a finished run reached", "warned",
                      r"--steps=30 is below the step this run already reached \(60\)"),
}

ENV = {**os.environ, "JAX_PLATFORMS": "cpu"}
RUN = ["--env=hopper-random", *TINY, "--status_seconds=0"]


def drive(cases: list[list[str]]) -> list[dict]:
    """The reports (``code``, ``stderr``, ...) of ``cases``, each ``[program, *args]``, run
    one after another in one subprocess on the CPU."""
    return run_programs(cases, env=ENV, timeout=1800)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def program(log: Path, name: str, *args: str, **popen) -> subprocess.Popen:
    """``python -m experiments.<name> ARGS``, its output into ``<log>.out`` / ``.err`` (a
    pipe nobody reads for minutes would fill and stop it)."""
    return subprocess.Popen([sys.executable, "-m", f"experiments.{name}", *args], cwd=REPO,
                            stdout=open(log.with_suffix(".out"), "w"),
                            stderr=open(log.with_suffix(".err"), "w"), text=True,
                            **{"env": ENV, **popen})


def wait_for_line(path: Path, pattern: str, timeout: float = 1200) -> str:
    """The text of ``path`` once a line of it matches ``pattern``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        text = path.read_text() if path.exists() else ""
        if re.search(pattern, text, re.M):
            return text
        time.sleep(0.2)
    raise AssertionError(f"no line matching {pattern!r} in {path}: {text[-3000:]}")


def signal_on_line(proc: subprocess.Popen, path: Path, pattern: str,
                   sig: int) -> threading.Thread:
    """Send ``sig`` to ``proc`` as soon as ``path`` shows a line matching ``pattern``."""
    def watch() -> None:
        wait_for_line(path, pattern)
        proc.send_signal(sig)

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    return watcher


def finished(proc: subprocess.Popen, log: Path, timeout: float = 1200) -> tuple[int, str]:
    """Exit status and stderr of a ``program``, once it ended."""
    proc.wait(timeout=timeout)
    return proc.returncode, log.with_suffix(".err").read_text()


class Outcomes:
    """Every case checked, every miss kept: one run of the probe names all that fail."""

    def __init__(self) -> None:
        self.problems: list[str] = []

    def expect(self, ok: bool, what: str) -> bool:
        if not ok:
            self.problems.append(what)
        return ok

    def check(self, case: str, code: int, stderr: str) -> re.Match | None:
        """The outcome ``CASES[case]`` names; the match of its line (None: missed)."""
        _, outcome, pattern = CASES[case]
        lines = [x for x in stderr.strip().splitlines() if x.strip()] or [""]
        said = f"{case}: exit {code}, stderr ...{stderr[-1500:]}"
        if not self.expect("Traceback" not in stderr and "Fatal" not in stderr, said):
            return None
        want = {"refused": 2, "stopped": 130}.get(outcome, 0)
        if not self.expect(code == want, f"exit {want} expected; {said}"):
            return None
        if outcome == "refused" and not self.expect(lines[-1].startswith("error: "), said):
            return None
        found = (re.search(pattern, lines[-1]) if outcome in ("refused", "stopped")
                 else next(filter(None, (re.search(pattern, x) for x in lines)), None))
        self.expect(found is not None, f"no line matches {pattern!r}; {said}")
        return found


def write_file(path: Path, **changes) -> Path:
    data = random_action_dataset("Hopper-v5", 200, seed=1)
    data.update(changes)
    with h5py.File(path, "w") as f:
        for key, value in data.items():
            f[key] = value
    return path


def test_every_case_has_its_outcome(hopper_file, tmp_path):
    data = random_action_dataset("Hopper-v5", 200, seed=1)
    strings = write_file(tmp_path / "strings.hdf5", rewards=data["rewards"].astype("S8"))
    one = {k: v[:1] for k, v in data.items()}
    one["next_observations"] = data["observations"][1:2]  # else no transition is left
    one_row = tmp_path / "one_row.hdf5"
    write_d4rl(one_row, one)
    wide = write_file(tmp_path / "wide.hdf5", actions=data["actions"] * 5)
    file_flag = f"--dataset={hopper_file}"
    torn_run, ckpt_run = tmp_path / "torn", tmp_path / "ckpts"
    torn_args = [*RUN, file_flag, "--eval_every=10", "--record_every=10", f"--out={torn_run}"]
    ckpt_args = [*RUN, file_flag, "--steps=20", "--eval_every=10", "--checkpoint_every=10",
                 f"--out={ckpt_run}"]
    missing_dir = tmp_path / "nonexistent" / "dir"

    # The programs with a signal, a peer that never comes, a size limit: side by side.
    port = free_port()
    distributed = ["--distributed", f"--coordinator=127.0.0.1:{port}", "--num_processes=2",
                   "--process_id=0", *RUN, file_flag, "--steps=10"]
    logs = {name: tmp_path / name for name in ("no_peer", "waiting", "full", "collect")}
    no_peer = program(logs["no_peer"], "train", *distributed, "--join_seconds=5",
                      f"--out={tmp_path / 'd1'}")
    # Waits (for a peer on a port of its own) until it gets a SIGTERM at the end.
    waiting = program(logs["waiting"], "train",
                      *[a.replace(str(port), str(free_port())) for a in distributed],
                      "--join_seconds=1800", f"--out={tmp_path / 'd2'}")
    limit = 16 * 1024

    def small_files():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    full = program(logs["full"], "train", *RUN, file_flag, "--steps=200", "--eval_every=50",
                   f"--out={tmp_path / 'full'}", preexec_fn=small_files,
                   env={k: v for k, v in ENV.items() if not k.startswith("JAX_COMP")})
    collect_work = tmp_path / "work"
    # A long warm-up (random actions, nothing to compile): the SIGTERM comes with the
    # first progress line, well inside training.
    collect = program(logs["collect"], "collect", "--env=hopper", "--size=100",
                      "--train_steps=100000", "--warmup=90000", "--log_every=200",
                      "--eval_every=100000", "--eval_episodes=1", "--checkpoint_every=100000",
                      "--hidden=16,16", "--batch_size=16", "--max_episode_steps=50",
                      f"--out={tmp_path / 'collected'}", f"--work_dir={collect_work}")
    watcher = signal_on_line(collect, logs["collect"].with_suffix(".out"), r"^\[train\] step",
                             signal.SIGTERM)

    with socket.socket(socket.AF_INET6 if socket.has_ipv6 else socket.AF_INET) as taken:
        taken.bind(("::" if socket.has_ipv6 else "0.0.0.0", 0))
        taken.listen()
        held = taken.getsockname()[1]
        first = {
            "sweep-K-zero": ["train", *[a for a in RUN if not a.startswith("--K=")],
                             file_flag, "--sweep_K=0,2"],
            "beta-nan": ["train", *RUN, file_flag, "--beta=nan"],
            "critic-lr-nan": ["train", *RUN, file_flag, "--critic_lr=nan"],
            "sweep-nan": ["train", *RUN, file_flag, "--sweep_beta=nan,1"],
            "coordinator-no-port": ["train", *RUN, file_flag, "--distributed",
                                    "--coordinator=notahost", "--num_processes=2",
                                    "--process_id=0"],
            "bad-port": ["train", *RUN, file_flag, "--distributed",
                         "--coordinator=localhost:99999", "--num_processes=2",
                         "--process_id=0"],
            "port-in-use": ["train", *RUN, file_flag, "--distributed",
                            f"--coordinator=localhost:{held}", "--num_processes=2",
                            "--process_id=0"],
            "rewards-strings": ["train", *RUN, f"--dataset={strings}"],
            "one-row": ["train", *RUN, f"--dataset={one_row}", "--steps=10",
                        f"--out={tmp_path / 'one'}"],
            "actions-out-of-range": ["train", *RUN, f"--dataset={wide}", "--steps=10",
                                     f"--out={tmp_path / 'wide'}"],
            "torn-record (first part)": ["train", *torn_args, "--steps=40"],
            "checkpoints-unreadable (first part)": ["train", *ckpt_args],
            "benchmark-repeats-0": ["benchmark", "--quick", "--repeats=0"],
            "benchmark-no-sections": ["benchmark", "--quick", "--sections="],
            "benchmark-json-missing-dir": ["benchmark", "--quick",
                                           f"--json={missing_dir / 'b.json'}"],
            "campaign-core": ["campaign", "--run", "--core=99",
                              f"--runs_dir={tmp_path / 'campaign'}"],
        }
        got = dict(zip(first, drive(list(first.values()))))
    seen = Outcomes()
    for case, result in got.items():
        if case in CASES:
            seen.check(case, result["code"], result["stderr"])
    seen.expect(not missing_dir.parent.exists(), "--json made its folder")
    for case, folder in (("one-row", "one"), ("actions-out-of-range", "wide")):
        config = tmp_path / folder / records.CONFIG_FILE
        warned = json.loads(config.read_text()).get("warnings", []) if config.exists() else []
        seen.expect(any(re.search(CASES[case][2], w) for w in warned),
                    f"{case}: config.json warnings {warned}")
    for part in ("torn-record (first part)", "checkpoints-unreadable (first part)"):
        assert got[part]["code"] == 0, got[part]["stderr"][-3000:]

    # The damage between the stages: a torn last record, two unreadable checkpoints.
    metrics = torn_run / records.EVAL_FILE
    text = metrics.read_text()
    metrics.write_text(text[:len(text) - len(text.splitlines()[-1]) // 2 - 1])
    for step in (10, 20):
        (ckpt_run / records.CHECKPOINT_DIR / f"ckpt_{step:010d}.npz").write_bytes(b"x" * 100)
    second = {"torn-record": ["train", *torn_args, "--steps=60"],
              "steps-lowered": ["train", *torn_args, "--steps=30"],
              "checkpoints-unreadable": ["train", *ckpt_args]}
    got = dict(zip(second, drive(list(second.values()))))
    for case, result in got.items():
        seen.check(case, result["code"], result["stderr"])
    steps = [r["step"] for r in records.read_jsonl(metrics)]
    seen.expect(steps == [10, 20, 30, 40, 50, 60], f"torn-record: evaluations at {steps}")
    warned = json.loads((torn_run / records.CONFIG_FILE).read_text()).get("warnings", [])
    seen.expect(any(re.search(CASES["steps-lowered"][2], w) for w in warned),
                f"steps-lowered: config.json warnings {warned}")
    left = sorted(p.name for p in (ckpt_run / records.CHECKPOINT_DIR).iterdir())
    seen.expect(left == ["ckpt_0000000010.npz", "ckpt_0000000020.npz"],  # kept, not replaced
                f"checkpoints-unreadable: left {left}")

    # The programs started at the beginning.
    code, err = finished(no_peer, logs["no_peer"])
    seen.check("no-peer", code, err)
    seen.expect(re.search(r"^waiting for 1 other process\(es\) at 127\.0\.0\.1:\d+", err,
                          re.M) is not None, f"no-peer: no waiting line in {err[-1500:]}")
    seen.check("disk-full", *finished(full, logs["full"]))
    code, err = finished(collect, logs["collect"])
    watcher.join(timeout=5)
    stopped = seen.check("collect-sigterm", code, err)
    if stopped:
        step = int(stopped.group(1))
        seen.expect(checkpoint_step(collect_work / "sac.npz") == step and step < 90_000,
                    f"collect-sigterm: checkpoint at {checkpoint_step(collect_work / 'sac.npz')}"
                    f", the line says {step}")

    # A signal while waiting for a peer is answered at once.
    wait_for_line(logs["waiting"].with_suffix(".err"), r"^waiting for 1 other process")
    t0 = time.monotonic()
    waiting.send_signal(signal.SIGTERM)
    code, err = finished(waiting, logs["waiting"], timeout=60)
    seen.expect(time.monotonic() - t0 < 10, "no-peer-signal: answered after 10 s")
    seen.check("no-peer-signal", code, err)
    assert not seen.problems, "\n".join(seen.problems)


def test_build_notes_lists_the_same_cases():
    notes = (REPO / "BUILD_NOTES.md").read_text()
    section = notes[notes.index("### Reliability: bad input and faults"):]
    section = section[:section.index("\n## ")]
    ids = re.findall(r"^\| `([A-Za-z0-9-]+)` \|", section, re.M)
    assert sorted(ids) == sorted(CASES)
