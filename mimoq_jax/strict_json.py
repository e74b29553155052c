"""JSON that any strict reader accepts.

Python's ``json`` writes NaN and infinities as the bare words ``NaN`` / ``Infinity``,
which are not JSON: ``jq``, JavaScript and most other readers refuse the whole file. A
number that is missing or not finite (a diverged seed's score, a rate not measured yet)
is written as ``null`` instead; readers of this project's files treat ``null`` as NaN.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np


def sanitize(obj: Any) -> Any:
    """``obj`` as plain JSON types, every non-finite float replaced by ``None``
    (recursively; NumPy scalars and arrays become Python numbers and lists)."""
    if isinstance(obj, dict):
        return {k: sanitize(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [sanitize(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return sanitize(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        value = float(obj)
        return value if math.isfinite(value) else None
    return obj


def dumps(obj: Any, **kwargs: Any) -> str:
    """``json.dumps`` of ``sanitize(obj)``; refuses (rather than writes) any NaN left."""
    return json.dumps(sanitize(obj), allow_nan=False, **kwargs)


def _refuse_constant(name: str) -> Any:
    raise ValueError(f"not JSON: bare {name}")


def loads(text: str) -> Any:
    """``json.loads`` that refuses the bare ``NaN`` / ``Infinity`` Python would accept."""
    return json.loads(text, parse_constant=_refuse_constant)
