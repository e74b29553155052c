"""Shared fixtures: small D4RL-format files the tests write themselves."""

import atexit
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

# One persistent compilation cache for the session, this process, the programs it starts
# and pytest-xdist's workers (they inherit it): the same tiny agents compile once instead
# of once per test. JAX reads these when it is first imported. The folder is new for each
# run and removed at its end, so a run never reads another's entries.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="mimoq-jax-cache-")
    atexit.register(shutil.rmtree, os.environ["JAX_COMPILATION_CACHE_DIR"], True)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "-1")  # every entry

import pytest

from experiments.cli import configure_cpu_compiles

# The programs' CPU compile flags, before JAX starts, for this process, the programs the
# tests start and xdist's workers: a test compiles as a user's run does, except that...
configure_cpu_compiles()
# ...the suite's compiles run at XLA's backend level 1, not the default 3. The suite is
# mostly compiling tiny agents, and measured here level 1 compiles them 1.4-4x faster
# (the tests' MIMO-Q K=3 16-unit init 3.4 s against 9.1 s, its 4-step chunk 7.2 against
# 10.3; TD3-BC's init 1.9 against 7.5) while they run no slower. The programs keep the
# default: level 1 ran the K=10 2x256 update at 17.7 against 23.2 updates/s. (Level 0 is
# not an option: it gave NaN gradients of a plain min over MIMO heads.) A user's own
# setting of the level wins.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                               + " --xla_backend_optimization_level=1").strip()

from mimoq_jax.data import write_d4rl  # noqa: E402
from mimoq_jax.training import Reporter  # noqa: E402
from tests.random_data import random_action_dataset  # noqa: E402

REPO = Path(__file__).resolve().parents[1]

# Tiny agent and evaluation, so an end-to-end run takes seconds on 2 CPU cores.
TINY = ["--hidden=16,16", "--actor_hidden=16,16", "--K=2", "--batch_size=32",
        "--eval_episodes=1", "--max_episode_steps=20"]


@pytest.fixture(scope="session")
def hopper_file(tmp_path_factory) -> Path:
    """3000 uniformly random Hopper-v5 transitions in the D4RL layout."""
    path = tmp_path_factory.mktemp("data") / "hopper_random_small.hdf5"
    write_d4rl(path, random_action_dataset("Hopper-v5", 3000, seed=0))
    return path


def run_train(*args: str, env: dict | None = None, check: bool = False,
              timeout: float = 300) -> subprocess.CompletedProcess:
    """``python -m experiments.train ARGS`` from the repo root, output captured."""
    full_env = {**os.environ, "JAX_PLATFORMS": "cpu", **(env or {})}
    return subprocess.run([sys.executable, "-m", "experiments.train", *args], cwd=REPO,
                          env=full_env, capture_output=True, text=True, check=check,
                          timeout=timeout)


class Collect(Reporter):
    """A training-loop reporter that keeps its messages and status lines (for asserts);
    ``on_status`` is called with each status (e.g. to request a stop)."""

    def __init__(self, on_status=None):
        self.messages, self.statuses, self.on_status = [], [], on_status

    def message(self, text):
        self.messages.append(text)

    def status(self, s):
        self.statuses.append(s)
        if self.on_status:
            self.on_status(s)
