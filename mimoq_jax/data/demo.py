"""The small dataset shipped inside the package, so a machine with no network can train."""

from __future__ import annotations

from pathlib import Path

from mimoq_jax.data.d4rl import DatasetNotFound

DEMO_ENV = "hopper-medium-replay"
DEMO_FILE = "hopper-medium-replay-demo.hdf5"


def demo_path() -> Path:
    """Path of the shipped demo dataset (made by ``experiments.collect``, see BUILD_NOTES)."""
    path = Path(__file__).parent / "demo" / DEMO_FILE
    if not path.exists():
        raise DatasetNotFound(str(path), "the demo dataset is not in this installation; "
                              "pass --env (and --dataset) or make data with "
                              "`python -m experiments.collect`")
    return path
