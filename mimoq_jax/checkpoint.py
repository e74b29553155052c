"""Atomic checkpoints of a (seeded) train state plus a JSON-able side record.

A checkpoint is one ``.npz`` file: the state's leaves in tree order, a strict-JSON blob
(``extra``: step, divergence and score bookkeeping) and optional named side arrays (the
training loop's metric windows, kept exactly in binary). It is written to a
temporary name and renamed, so a killed writer never leaves a half file under the real
name; a corrupt file (cut short, bad CRC) fails to load and the older one is used.
"""

from __future__ import annotations

import json
import os
import re
import zipfile
from pathlib import Path
from typing import Any

import jax
import numpy as np

from mimoq_jax import strict_json
from mimoq_jax.atomic import atomic_path
from mimoq_jax.errors import UserError

# A checkpoint's file name (``CheckpointManager.path``), the one pattern every reader uses.
CHECKPOINT_NAME = re.compile(r"^ckpt_(\d{10})\.npz$")
SET_ASIDE_SUFFIX = ".corrupt"  # a checkpoint that did not load, renamed out of the names
_ARRAY = "aux_"  # prefix of the side arrays' names in the file


class CheckpointError(UserError):
    """A checkpoint that cannot be read or does not fit the expected state."""


def save_checkpoint(path: str | os.PathLike, state: Any, extra: dict,
                    side_arrays: dict[str, np.ndarray] | None = None) -> None:
    """Write ``state`` (any pytree of arrays), ``extra`` and ``side_arrays`` to ``path``
    atomically. ``load_checkpoint`` hands the side arrays back as ``extra["arrays"]``."""
    path = Path(path)
    leaves = [np.asarray(x) for x in jax.tree.leaves(state)]
    arrays = {f"leaf_{i:05d}": leaf for i, leaf in enumerate(leaves)}
    arrays.update({_ARRAY + k: np.asarray(v) for k, v in (side_arrays or {}).items()})
    arrays["extra_json"] = np.frombuffer(strict_json.dumps(extra).encode(), dtype=np.uint8)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, **arrays)
        f.flush()
        os.fsync(f.fileno())


def load_checkpoint(path: str | os.PathLike, template: Any) -> tuple[Any, dict]:
    """Read a checkpoint into the structure of ``template`` (shapes and dtypes checked);
    its side arrays, if any, come back as ``extra["arrays"]``."""
    path = Path(path)
    try:
        with np.load(path) as f:
            extra = json.loads(bytes(f["extra_json"]).decode())
            names = sorted(n for n in f.files if n.startswith("leaf_"))
            leaves = [f[n] for n in names]
            side = {n[len(_ARRAY):]: f[n] for n in f.files if n.startswith(_ARRAY)}
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError) as e:
        raise CheckpointError(f"{path}: unreadable checkpoint ({e})") from None
    ref_leaves, treedef = jax.tree.flatten(template)
    if len(leaves) != len(ref_leaves):
        raise CheckpointError(f"{path}: holds {len(leaves)} arrays, the run expects "
                              f"{len(ref_leaves)} (different config?)")
    for i, (got, ref) in enumerate(zip(leaves, ref_leaves)):
        if got.shape != np.shape(ref) or got.dtype != np.asarray(ref).dtype:
            raise CheckpointError(f"{path}: array {i} is {got.dtype}{list(got.shape)}, the "
                                  f"run expects {np.asarray(ref).dtype}{list(np.shape(ref))}")
    if side:
        extra["arrays"] = side
    return jax.tree.unflatten(treedef, leaves), extra


class CheckpointManager:
    """``<dir>/ckpt_<step>.npz``, keeping the newest ``keep`` files."""

    def __init__(self, directory: str | os.PathLike, keep: int = 2):
        self.directory = Path(directory)
        self.keep = keep

    def steps(self) -> list[int]:
        """Steps of the checkpoints on disk, newest first."""
        if not self.directory.is_dir():
            return []
        found = (CHECKPOINT_NAME.match(p.name) for p in self.directory.iterdir())
        return sorted((int(m.group(1)) for m in found if m), reverse=True)

    def path(self, step: int) -> Path:
        return self.directory / f"ckpt_{step:010d}.npz"

    def save(self, step: int, state: Any, extra: dict,
             side_arrays: dict[str, np.ndarray] | None = None) -> Path:
        self.directory.mkdir(parents=True, exist_ok=True)
        path = self.path(step)
        save_checkpoint(path, state, extra, side_arrays)
        for old in self.steps()[self.keep:]:
            self.path(old).unlink(missing_ok=True)
        return path

    def restore_latest(self, template: Any) -> tuple[Any | None, dict | None, list[str]]:
        """``(state, extra, warnings)`` of the newest checkpoint that loads, with one warning
        per newer one that did not; ``(None, None, [])`` when there is none.

        A newer one that does not load is set aside (``<name>.corrupt``, never taken for a
        checkpoint), so it is not kept as one of the newest ``keep`` beside the run that
        resumes from the older one. When there are checkpoints and none loads,
        ``CheckpointError`` names each: the progress they hold is not thrown away by a
        silent start from step 0."""
        failed: list[tuple[int, CheckpointError]] = []
        for step in self.steps():
            try:
                state, extra = load_checkpoint(self.path(step), template)
            except CheckpointError as e:
                failed.append((step, e))
                continue
            warnings = [f"skipping corrupt checkpoint: {e}; set aside as "
                        f"{self.set_aside(bad).name}" for bad, e in failed]
            return state, extra, warnings
        if failed:
            raise CheckpointError(
                f"no checkpoint in {self.directory} can be read "
                f"({'; '.join(str(e) for _, e in failed)}); the run's progress is in them: "
                "restore or remove them, or pass --noresume to start over from step 0 "
                "(deleting them)")
        return None, None, []

    def remove_all(self) -> None:
        """Delete every checkpoint, and the ones set aside as corrupt."""
        if not self.directory.is_dir():
            return
        for step in self.steps():
            self.path(step).unlink(missing_ok=True)
        for p in self.directory.iterdir():
            if (p.name.endswith(SET_ASIDE_SUFFIX)
                    and CHECKPOINT_NAME.match(p.name[:-len(SET_ASIDE_SUFFIX)])):
                p.unlink(missing_ok=True)

    def set_aside(self, step: int) -> Path:
        """Rename the checkpoint of ``step`` out of the checkpoint names (kept for a look)."""
        path = self.path(step)
        aside = path.with_name(path.name + SET_ASIDE_SUFFIX)
        os.replace(path, aside)
        return aside
