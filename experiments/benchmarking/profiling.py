"""Pure helpers for measuring cost: repeat statistics, XLA cost / memory analysis, parameter
bytes against their closed forms, and the split batch size. No timing, no I/O: the clocks
are ``timing``'s, the files the benchmark program's.
"""

from __future__ import annotations

import math
import statistics
from typing import Any, Sequence

import jax
import numpy as np

from mimoq_jax.networks import ensemble_param_count, mimo_param_count

# Fields of XLA's ``CompiledMemoryStats`` that the benchmark records (those present).
MEMORY_FIELDS = ("temp_size_in_bytes", "peak_memory_in_bytes", "argument_size_in_bytes",
                 "output_size_in_bytes", "alias_size_in_bytes",
                 "generated_code_size_in_bytes")


def summarize(values: Sequence[float]) -> dict[str, float]:
    """``median``, ``min``, ``max`` and ``n`` of repeated measurements."""
    if not values:
        raise ValueError("summarize needs at least one value")
    vals = [float(v) for v in values]
    return {"median": statistics.median(vals), "min": min(vals), "max": max(vals),
            "n": len(vals)}


def ratio(numerator: float | None, denominator: float | None) -> float | None:
    """``numerator / denominator``, or ``None`` where either is missing or the divisor is 0."""
    if numerator is None or denominator is None or denominator == 0:
        return None
    return numerator / denominator


def cost_analysis_dict(compiled: Any) -> dict[str, float]:
    """``compiled.cost_analysis()`` as one dict: JAX versions return a dict, a list of dicts
    (one per computation) or ``None``; a list is summed key by key."""
    try:
        analysis = compiled.cost_analysis()
    except Exception:  # noqa: BLE001 - some backends do not implement it
        return {}
    if analysis is None:
        return {}
    if isinstance(analysis, dict):
        return {k: float(v) for k, v in analysis.items() if _is_number(v)}
    total: dict[str, float] = {}
    for part in analysis:
        for k, v in (part or {}).items():
            if _is_number(v):
                total[k] = total.get(k, 0.0) + float(v)
    return total


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(
        value, bool)


def flops_of(compiled: Any) -> float | None:
    """XLA's FLOP count of a compiled computation, ``None`` where the backend gives none.

    XLA counts a ``while`` (``lax.scan``) body once, not times its trip count, and a
    ``cond`` as its most expensive branch; callers correct for both (see
    ``average_update_flops``)."""
    flops = cost_analysis_dict(compiled).get("flops")
    return flops if flops is not None and flops > 0 else None


def memory_of(compiled: Any) -> dict[str, int]:
    """The fields of ``compiled.memory_analysis()`` that exist on this backend, in bytes."""
    try:
        stats = compiled.memory_analysis()
    except Exception:  # noqa: BLE001
        return {}
    if stats is None:
        return {}
    return {name: int(getattr(stats, name)) for name in MEMORY_FIELDS
            if isinstance(getattr(stats, name, None), (int, np.integer))}


def average_update_flops(update_flops: float | None, actor_flops: float | None,
                         policy_freq: int) -> float | None:
    """FLOPs of an average update. XLA counts the lazy actor ``cond`` as if the actor step
    ran every time; it runs once every ``policy_freq`` updates, so
    ``update - (1 - 1 / policy_freq) * actor``."""
    if update_flops is None or actor_flops is None:
        return None
    return update_flops - (1.0 - 1.0 / policy_freq) * actor_flops


def tree_bytes(tree: Any) -> int:
    """Total bytes of the array leaves of a pytree."""
    return int(sum(np.dtype(x.dtype).itemsize * math.prod(x.shape)
                   for x in jax.tree.leaves(tree)))


def tree_size(tree: Any) -> int:
    """Total number of elements of the array leaves of a pytree."""
    return int(sum(math.prod(x.shape) for x in jax.tree.leaves(tree)))


def layer_dims(in_dim: int, hidden_dims: Sequence[int], out_dim: int = 1) -> tuple[int, ...]:
    """``(in, h1, ..., out)``: the layer sizes of a critic on ``in_dim = obs + act`` inputs."""
    return (int(in_dim), *map(int, hidden_dims), int(out_dim))


def critic_param_formula(kind: str, dims: Sequence[int], num_members: int,
                         layer_norm: bool = False) -> int:
    """Closed-form parameter count of a critic with layer sizes ``dims``: the networks'
    own formulas (``mimo``: one shared ``W`` per layer plus per-member ``v, s, b``;
    ``ensemble``: K dense nets; ``layer_norm``: with its scales and offsets)."""
    if kind == "mimo":
        return mimo_param_count(dims, num_members, layer_norm)
    if kind == "ensemble":
        return ensemble_param_count(dims, num_members, layer_norm)
    raise ValueError(f"unknown critic {kind!r}")


def split_batch_size(batch_size: int, num_members: int) -> int:
    """The multiple of ``K`` nearest to ``batch_size`` (ties go up, never below ``K``):
    ``batching='split'`` needs ``B % K == 0`` (256 rows at K = 10 become 260)."""
    k = int(num_members)
    down = max(k, (batch_size // k) * k)
    up = -(-batch_size // k) * k
    return down if batch_size - down < up - batch_size else up


def matmul_flops(m: int, k: int, n: int) -> float:
    """FLOPs of an ``(m, k) @ (k, n)`` product (a multiply and an add per term)."""
    return 2.0 * m * k * n
