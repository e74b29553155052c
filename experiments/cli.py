"""How the programs end on a known failure: one line on stderr and a status, no traceback
unless ``--verbosity`` asks for it. Every program's user mistakes are ``UserError``s
(``mimoq_jax.errors``); this is the one place that turns them into that line."""

from __future__ import annotations

import math
import os
import sys
from pathlib import Path
from typing import Any, Callable

from mimoq_jax.errors import UserError

# A user mistake, or the system refusing a file the user named.
USER_ERRORS: tuple[type[BaseException], ...] = (UserError, OSError)


def configure_host_devices() -> None:
    """Split the host into one XLA CPU device per core, before JAX is imported, so seeds
    run side by side (``mimoq_jax.seeds.SeedRunner``). A user's own setting wins."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        os.environ["XLA_FLAGS"] = (
            f"{flags} --xla_force_host_platform_device_count={os.cpu_count() or 1}").strip()


# XLA's newer CPU fusion emitters take about a third longer to compile an update here (the
# tests' MIMO-Q K=3 16-unit update: 5.1-6.9 s against 3.5-4.0 s) and ran the K=10 2x256
# update no faster (26.6-29.8 against 29.6-29.9 updates/s), so the programs and the tests
# compile with the older emitters. A user's own setting of the flag wins.
CPU_COMPILE_FLAGS = ("--xla_cpu_use_fusion_emitters=false",)


def configure_cpu_compiles() -> None:
    """Add ``CPU_COMPILE_FLAGS`` to ``XLA_FLAGS`` before JAX is imported."""
    flags = os.environ.get("XLA_FLAGS", "")
    extra = [f for f in CPU_COMPILE_FLAGS if f.split("=")[0] not in flags]
    if extra:
        os.environ["XLA_FLAGS"] = " ".join([flags, *extra]).strip()


def quiet_library_logs() -> None:
    """Keep libraries' start-up notes (no TPU found, font cache built) off the terminal."""
    import logging
    for name in ("jax._src.xla_bridge", "jax._src.distributed", "matplotlib",
                 "matplotlib.font_manager"):
        logging.getLogger(name).setLevel(logging.WARNING)


def run_reporting(body: Callable[[], None],
                  errors: tuple[type[BaseException], ...] = USER_ERRORS,
                  verbosity: int = 0,
                  interrupted: str | Callable[[KeyboardInterrupt], str] = "interrupted",
                  hard_exit_on_interrupt: bool = False) -> None:
    """Run ``body``; ``errors`` end as ``error: <message>`` (exit 2), Ctrl-C as
    ``interrupted`` (exit 130; a function of the interrupt gives a line that says what
    was saved).

    ``hard_exit_on_interrupt``: leave with ``os._exit`` after flushing, for a program that
    may still have a computation running in a background thread (the interpreter's normal
    shutdown would wait for it, or tear the runtime down under it)."""
    try:
        body()
    except errors as e:
        if verbosity > 0:
            raise
        print(f"error: {_one_line(e)}", file=sys.stderr)
        if getattr(e, "leave_at_once", False):
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(2)
        sys.exit(2)
    except KeyboardInterrupt as e:
        print(interrupted if isinstance(interrupted, str) else interrupted(e), file=sys.stderr)
        if hard_exit_on_interrupt:
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(130)
        sys.exit(130)


def parse_flags_one_line(argv: list[str]) -> list[str]:
    """absl's flag parsing, with a malformed flag reported as one line and exit status 2
    (absl's own parser prints a usage hint after it and exits 1). For ``app.run``'s
    ``flags_parser``."""
    from absl import flags
    try:
        rest = flags.FLAGS(argv)
        refuse_nonfinite_floats(flags.FLAGS)
        return rest
    except (flags.Error, UserError) as e:
        print(f"error: {_one_line(e)}", file=sys.stderr)
        sys.exit(2)


def refuse_nonfinite_floats(values: Any) -> None:
    """Refuse a float flag given as NaN or infinity (absl takes ``--beta=nan``): no
    setting of these programs means anything there, and a NaN would only show up as a
    diverged run much later."""
    for name in values:
        flag = values[name]
        value = flag.value
        if (flag.present and isinstance(value, float) and not isinstance(value, bool)
                and not math.isfinite(value)):
            raise UserError(f"--{name}={value}: expected a finite number")


def _one_line(e: BaseException) -> str:
    if isinstance(e, OSError) and e.filename is not None:
        return f"{e.filename}: {e.strerror or e}"
    return " ".join(str(e).split())


def check_output_file(flag: str, path: str | os.PathLike, make_folder: bool = True) -> Path:
    """``path`` as a file a program may write: refuse a folder, a missing parent that
    cannot be made (``make_folder=False``: a missing parent at all, for a file flag
    where a typo should not leave new folders behind), or one that is not writable,
    naming ``--flag``."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"--{flag} {path}: is a folder; name a file")
    parent = path.parent if str(path.parent) else Path(".")
    if not make_folder and not parent.is_dir():
        raise UserError(f"--{flag}={path}: folder {parent} does not exist; make it first, "
                        "or name a file in an existing folder")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"--{flag} {path}: cannot make its folder ({e.strerror or e})") from None
    if not os.access(parent, os.W_OK):
        raise UserError(f"--{flag} {path}: folder {parent} is not writable")
    return path
