"""How the programs end on a known failure: one line on stderr and a status, no traceback
unless ``--verbosity`` asks for it."""

from __future__ import annotations

import sys
from typing import Callable


def run_reporting(body: Callable[[], None], errors: tuple[type[BaseException], ...],
                  verbosity: int, interrupted: str) -> None:
    """Run ``body``; ``errors`` end as ``error: <message>`` (exit 2), Ctrl-C as
    ``interrupted`` (exit 130)."""
    try:
        body()
    except errors as e:
        if verbosity > 0:
            raise
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print(interrupted, file=sys.stderr)
        sys.exit(130)
