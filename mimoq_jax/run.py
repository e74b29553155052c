"""A run folder: one run's identity, records, checkpoints and summary (see ``records``).

A folder belongs to one run. Its identity -- the agent's settings, the sweep grid, the
seeds, the data's identity (path or id, rows, content hash or the file's own id) and the
evaluation settings -- is written into ``config.json`` when the run starts; opening the
folder again with a different identity is refused with one line naming what differs,
so a real dataset never resumes a demo's checkpoint. Provenance (package versions, git
commit, flags) is recorded beside it but not compared: a resumed run may use a newer jax.

A folder is also owned by one process at a time (``FolderLock``): a second process with
the same folder is refused, naming the first, before it reads or writes anything there.
The N processes of one multi-process run (``mimoq_jax.distributed``) share a folder:
process 0 holds the lock for all of them, and each writes its own record files.
"""

from __future__ import annotations

import dataclasses
import fcntl
import importlib.metadata
import json
import os
import socket
import subprocess
import time
from pathlib import Path
from typing import Any, Iterable

from mimoq_jax import records, strict_json
from mimoq_jax.atomic import atomic_path, naming
from mimoq_jax.checkpoint import CheckpointManager
from mimoq_jax.config import Config
from mimoq_jax.errors import UserError

PACKAGES = ("jax", "jaxlib", "flax", "optax", "mujoco", "gymnasium", "numpy")


def package_versions(names: Iterable[str] = PACKAGES) -> dict[str, str | None]:
    """Installed versions of ``names`` (None for one that is not installed)."""
    out = {}
    for name in names:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out


def git_commit(where: Path | None = None) -> str | None:
    """The commit of the checkout holding this package (``+dirty`` with local changes);
    None outside a git checkout."""
    where = where or Path(__file__).resolve().parent
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=where, capture_output=True,
                                text=True, timeout=10)
        if commit.returncode:
            return None
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=where, capture_output=True, text=True, timeout=10)
        return commit.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return None


def _flatten(obj: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out or {prefix.rstrip("."): {}}
    return {prefix.rstrip("."): obj}


def _added_setting_defaults() -> dict[str, Any]:
    """``config.<field>`` -> the field's default, as written to ``config.json``."""
    fields = {f.name: f.default for f in dataclasses.fields(Config)
              if f.default is not dataclasses.MISSING}
    return _flatten({"config": json.loads(strict_json.dumps(fields))})


def identity_differences(old: dict, new: dict) -> list[str]:
    """``"key: old -> new"`` for each dotted key whose value differs, sorted.

    A setting the older record lacks is no difference while the new run keeps its
    default: a setting is only ever added with a default that keeps the earlier behaviour,
    so a run started before it was added resumes."""
    a, b = _flatten(old), _flatten(new)
    added = _added_setting_defaults()
    return [f"{k}: {a.get(k, '(absent)')} -> {b.get(k, '(absent)')}"
            for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)
            and not (k not in a and k in added and b.get(k) == added[k])]


def default_folder(dataset: Any, config: Any, seed: int, root: str = "runs") -> Path:
    """``<root>/<env>-<data>-<algo>-K<K>-s<seed>``: the data part (``demo``, ``d4rl``,
    ``minari``, ``collected``, ``file-<content hash>``) keeps the demo and a real dataset
    of the same name -- or two different files -- out of each other's folders."""
    tag = dataset.source
    if tag == "file":
        tag = f"file-{str(dataset.identity.get('sha256', ''))[:8]}"
    return Path(root) / (f"{dataset.spec.name}-{tag}-{config.algo}-K{config.num_members}"
                         f"-s{seed}")


class FolderBusy(UserError):
    """The run folder is held by another process (or another ``RunFolder`` here)."""


def _holder_record() -> dict:
    return {"pid": os.getpid(), "host": socket.gethostname(),
            "started": time.strftime("%Y-%m-%d %H:%M:%S %z")}


def _describe_holder(fd: int) -> str:
    """What the lock file says about the process holding it."""
    try:
        holder = json.loads(os.pread(fd, 4096, 0).decode() or "{}")
        return (f"pid {int(holder['pid'])} on {holder['host']}, started "
                f"{holder['started']}")
    except (OSError, ValueError, KeyError, TypeError):
        return "pid unknown: the lock file does not say"  # caught mid-write


class FolderLock:
    """An exclusive ``flock`` on one file, held from ``acquire`` to ``release``.

    The kernel drops a ``flock`` when its holder exits by any means (SIGKILL included),
    so a lock left behind by a dead process never blocks a later run; the file itself
    stays, naming its last holder (pid, host, start time) for the refusal message."""

    def __init__(self, path: Path, folder: Path):
        self.path, self.folder = path, folder
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def _busy(self, fd: int) -> FolderBusy:
        return FolderBusy(f"--out {self.folder}: in use by another run ({_describe_holder(fd)}); "
                          "wait for it to end or stop it, or use another --out")

    def check_free(self) -> None:
        """Raise ``FolderBusy`` when another holder has the lock; creates nothing."""
        if self.held or not self.path.is_file():
            return
        try:
            fd = os.open(self.path, os.O_RDONLY)
        except OSError:
            return  # unreadable: ``acquire`` will say why
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            fcntl.flock(fd, fcntl.LOCK_UN)
        except BlockingIOError:
            raise self._busy(fd) from None
        finally:
            os.close(fd)

    def acquire(self) -> None:
        """Take the lock (the folder must exist) and write this process into the file;
        ``FolderBusy`` naming the holder when another has it."""
        if self.held:
            return
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            busy = self._busy(fd)
            os.close(fd)
            raise busy from None
        # Truncated only now: opening must not erase what the holder wrote.
        os.ftruncate(fd, 0)
        os.pwrite(fd, (strict_json.dumps(_holder_record()) + "\n").encode(), 0)
        self._fd = fd

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the only descriptor drops the flock
            self._fd = None


class RunFolder:
    """The files of one run under ``path`` (names in ``mimoq_jax.records``).

    ``open`` takes the folder's lock and ``close`` gives it back (also a context
    manager); the process exiting gives it back too. ``process``: this process's index in
    a multi-process run; its records go to its own files, and only process 0 (which
    holds the lock for the run) checks or takes the lock."""

    def __init__(self, path: str | os.PathLike, keep_checkpoints: int = 2, process: int = 0):
        self.path = Path(path)
        self.process = process
        self.checkpoints = CheckpointManager(self.path / records.CHECKPOINT_DIR,
                                             keep=keep_checkpoints)
        self.lock = FolderLock(self.path / records.LOCK_FILE, self.path)

    def __enter__(self) -> "RunFolder":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        """Give the folder back to other processes."""
        self.lock.release()

    @property
    def config_path(self) -> Path:
        return self.path / records.CONFIG_FILE

    @property
    def eval_path(self) -> Path:
        return self.path / records.part_file(records.EVAL_FILE, self.process)

    @property
    def train_path(self) -> Path:
        return self.path / records.part_file(records.TRAIN_FILE, self.process)

    def record_paths(self) -> list[Path]:
        """Every process's record files in the folder (a run of another process count
        may have written some)."""
        return [p for name in (records.EVAL_FILE, records.TRAIN_FILE)
                for p in records.part_paths(self.path, name)]

    def check_usable(self) -> None:
        """Refuse a path that is a file, a non-empty folder that is not a run folder
        (holds no ``config.json``), or a folder another process holds, before anything is
        read or written."""
        if self.path.exists() and not self.path.is_dir():
            raise UserError(f"--out {self.path}: is a file, not a run folder")
        existing = next(p for p in (self.path, *self.path.parents) if p.exists())
        if not existing.is_dir():
            raise UserError(f"--out {self.path}: {existing} is a file, not a folder")
        if not os.access(existing, os.W_OK):
            raise UserError(f"--out {self.path}: {existing} is not writable")
        if self.path.is_dir() and self.process == 0:
            self.lock.check_free()
        if self.path.is_dir() and not self.config_path.is_file():
            ours = (records.CHECKPOINT_DIR, records.LOCK_FILE)
            if any(p.name not in ours for p in self.path.iterdir()):
                raise UserError(f"--out {self.path}: a folder that holds other files and no "
                                f"{records.CONFIG_FILE}: not a run folder; name a new one")

    def open(self, identity: dict, provenance: dict) -> None:
        """Create the folder or re-open the same run's, take its lock (held until
        ``close``) and write ``config.json``.

        Raises ``UserError`` when the folder holds another run (naming what differs), is
        in use by another process (``FolderBusy``, naming it) or cannot be written."""
        self.check_usable()
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            self.lock.acquire()
        except OSError as e:
            raise UserError(f"--out {self.path}: cannot write ({e.strerror or e})") from None
        try:
            self._check_identity_and_write(identity, provenance)
        except BaseException:
            self.close()
            raise

    def _check_identity_and_write(self, identity: dict, provenance: dict) -> None:
        if self.config_path.is_file():
            try:
                old = json.loads(self.config_path.read_text())
            except (OSError, json.JSONDecodeError) as e:
                raise UserError(f"{self.config_path}: unreadable ({e}); not a run folder "
                                "of this program") from None
            if not isinstance(old, dict) or "identity" not in old:
                raise UserError(f"{self.config_path}: written by an older version (no "
                                "identity record); use another --out")
            now = json.loads(strict_json.dumps(identity))  # as written: NaN as null
            diff = identity_differences(old["identity"], now)
            if diff:
                more = f" (and {len(diff) - 3} more)" if len(diff) > 3 else ""
                raise UserError(f"{self.path} holds another run ({'; '.join(diff[:3])}{more}); "
                                "use another --out")
        try:
            records.write_json(self.config_path, {"identity": identity, **provenance})
        except OSError as e:
            raise UserError(f"--out {self.path}: cannot write ({e.strerror or e})") from None

    def add_warnings(self, warnings: list[str]) -> None:
        """Record what the run noticed but ran with (``config.json``'s ``warnings``, each
        once), for whoever reads the folder later."""
        config = self.config()
        if not config:
            return
        known = config.get("warnings") or []
        config["warnings"] = known + [w for w in warnings if w not in known]
        try:
            records.write_json(self.config_path, config)
        except OSError as e:
            raise UserError(f"--out {self.path}: cannot write ({e.strerror or e})") from None

    def config(self) -> dict:
        """The ``config.json`` record ({} when absent or unreadable)."""
        try:
            return json.loads(self.config_path.read_text())
        except (OSError, json.JSONDecodeError):
            return {}

    def restore(self, template: Any) -> tuple[Any | None, dict | None, list[str]]:
        """The newest checkpoint that loads into ``template``'s structure (see
        ``CheckpointManager.restore_latest``); records past it are dropped."""
        state, extra, warnings = self.checkpoints.restore_latest(template)
        step = int(extra["step"]) if extra else 0
        for path in self.record_paths():
            records.truncate_jsonl(path, step)
        return state, extra, warnings

    def start_fresh(self) -> None:
        """Forget earlier records and checkpoints (``resume=False``), so a later resume
        cannot pick up a checkpoint of the run this one replaced."""
        for path in self.record_paths():
            path.unlink(missing_ok=True)
        self.checkpoints.remove_all()  # a replaced run's set-aside files too

    def save_checkpoint(self, step: int, state: Any, extra: dict,
                        side_arrays: dict | None = None) -> Path:
        return self.checkpoints.save(step, state, extra, side_arrays)

    def rows_recorded(self, name: str, step: int) -> set[int]:
        """The rows with a record of ``step`` in any process's file ``name``."""
        return {r.get("row", 0) for path in records.part_paths(self.path, name)
                for r in records.read_jsonl(path, warn=False) if r["step"] == step}

    def write_back(self, name: str, recs: list[dict]) -> bool:
        """Put one step's records ``recs`` (this process's rows, as a checkpoint kept the
        newest ones written) back into its file ``name`` where no process's file holds
        them any more (a torn last line), in the order they were written; False when
        none was missing."""
        step = recs[0]["step"]
        have = self.rows_recorded(name, step)
        lost = [r for r in recs if r.get("row", 0) not in have]
        if not lost:
            return False
        path = self.path / records.part_file(name, self.process)
        held = records.read_jsonl(path, warn=False)
        at_step = sorted([r for r in held if r["step"] == step] + lost,
                         key=lambda r: r.get("row", 0))
        kept = ([r for r in held if r["step"] < step] + at_step
                + [r for r in held if r["step"] > step])
        with atomic_path(path) as tmp:
            tmp.write_text("".join(strict_json.dumps(r) + "\n" for r in kept))
        return True

    def append(self, path: Path, recs: list[dict]) -> None:
        """Append records as strict JSON lines and flush them to disk (a kill loses at
        most a partial line)."""
        with naming(path), open(path, "a") as f:
            for r in recs:
                f.write(strict_json.dumps(r) + "\n")
            f.flush()
            os.fsync(f.fileno())

    def write_summary(self, summary: dict) -> None:
        records.write_json(self.path / records.SUMMARY_FILE, summary)
