"""The tests' one driver of the absl programs: many command lines parsed and run in ONE
subprocess, one after another (a program's flags cannot be defined twice in a process, and
a subprocess per case would pay the imports each time).

A case is a train command line (``["--env=...", "--dry_run"]``), ``["PROBE", ...]`` (train's
flags parsed, nothing run), or one starting with the program it runs (``"train"``,
``"benchmark"``, ``"collect"``, ``"campaign"``); cases of one program must come together.
Each comes back as ``{"code", "stdout", "stderr"}`` plus, for train, ``"config"`` (every
Config flag's parsed value as text).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

DRIVER = r"""
import contextlib, importlib, io, json, sys
from absl import app, flags, logging
from experiments import cli
baseline = set(flags.FLAGS)  # absl's own flags (--verbosity, ...)
out, loaded = [], []


def load(program):
    # One program's flags at a time (each has its own --seed, --hidden, ...): the previous
    # program's flags are deleted, so the programs must come one after another.
    if loaded and loaded[-1][0] == program:
        return loaded[-1][1]
    assert program not in [p for p, _ in loaded], f"{program} again: group the cases"
    for name in set(flags.FLAGS) - baseline:
        delattr(flags.FLAGS, name)
    module = importlib.import_module(f"experiments.{program}")
    if hasattr(module, "define_flags"):  # collect, plot: defined when run as programs
        module.define_flags()
    loaded.append((program, module))
    return module


for argv in json.loads(sys.argv[1]):
    probe = argv[:1] == ["PROBE"]  # train, parse only
    named = argv[:1] in (["train"], ["benchmark"], ["collect"], ["campaign"])
    program = argv[0] if named else "train"
    argv = argv[1:] if probe or named else argv
    module = load(program)
    flags.FLAGS.unparse_flags()
    out_text, err, code = io.StringIO(), io.StringIO(), None
    if program == "train":
        from experiments import config_flags
        argv = config_flags.accept_no_underscore(
            argv, config_flags.bool_flag_names(module.CONFIG_FLAGS))
    with contextlib.redirect_stdout(out_text), contextlib.redirect_stderr(err):
        try:
            cli.parse_flags_one_line([program, *argv])
            if not probe:
                module.main([program])
                code = 0
        except SystemExit as e:
            code = e.code
    report = {"code": code, "stdout": out_text.getvalue(), "stderr": err.getvalue()}
    if program == "train":
        report["config"] = {f: str(module.FLAGS[n].value)
                            for f, n in module.CONFIG_FLAGS.items()}
    out.append(report)
print("RESULTS" + json.dumps(out))
"""



def run_programs(cases: list[list[str]], env: dict | None = None,
                 timeout: float = 300) -> list[dict]:
    """The reports of ``cases``, in order (see the module docstring), from one subprocess
    with environment ``env`` (default: this one's) given ``timeout`` seconds in all."""
    proc = subprocess.run([sys.executable, "-c", DRIVER, json.dumps(cases)], cwd=REPO,
                          env=env, capture_output=True, text=True, timeout=timeout)
    line = next((x for x in proc.stdout.splitlines() if x.startswith("RESULTS")), None)
    assert line, proc.stderr[-3000:]
    return json.loads(line[len("RESULTS"):])
