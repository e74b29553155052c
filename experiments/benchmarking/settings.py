"""What one benchmark run measures: the frozen settings and the quick / full defaults."""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

from mimoq_jax.config import Config

SECTIONS = ("throughput", "end_to_end", "forward", "argmin", "seeds", "dispatch",
            "algorithms")
DEFAULT_SECTIONS = ("throughput", "end_to_end", "forward", "argmin", "seeds", "dispatch")

# name, critic, batching
VARIANTS = (("mimo-tile", "mimo", "tile"), ("mimo-split", "mimo", "split"),
            ("ensemble", "ensemble", "tile"))
VARIANT_NAMES = tuple(v[0] for v in VARIANTS)
# The naive ensemble is always measured: at K = 1 it is the dense net every ratio divides by.
BASELINE_VARIANT = "ensemble"

FULL: dict[str, Any] = {
    "ks": (1, 2, 5, 10, 20, 50), "repeats": 5, "chunk": 50, "min_time": 1.0,
    "seeds": (1, 2, 4, 8), "seeds_chunk": 20, "argmin_ks": (10, 50),
    "dispatch_steps": 1000, "end_to_end_ks": (1, 2, 10), "end_to_end_chunks": 4,
    "end_to_end_chunk": None,
    "algorithm_steps": 20}
# Quick reuses the throughput section's compiled chunk for the dispatch comparison
# (dispatch_steps left to the chunk): compiling dominates a short run on a CPU.
QUICK: dict[str, Any] = {
    "ks": (1, 10), "repeats": 3, "chunk": 10, "min_time": 0.2, "seeds": (1, 2),
    "seeds_chunk": 2, "argmin_ks": (10,), "dispatch_steps": None, "end_to_end_ks": (10,),
    "end_to_end_chunks": 3, "end_to_end_chunk": None, "algorithm_steps": 4}


@dataclasses.dataclass(frozen=True)
class Settings:
    """Everything one run of the benchmark depends on (recorded in the JSON)."""

    ks: tuple[int, ...]
    repeats: int
    chunk: int
    min_time: float
    seeds: tuple[int, ...]
    seeds_k: int
    seeds_chunk: int
    argmin_ks: tuple[int, ...]
    dispatch_steps: int
    dispatch_k: int
    end_to_end_ks: tuple[int, ...]
    end_to_end_chunks: int
    end_to_end_chunk: int
    algorithms: tuple[str, ...] | None
    algorithm_steps: int
    sections: tuple[str, ...]
    # The critic variants measured (names of ``VARIANTS``), the baseline always among them.
    variants: tuple[str, ...] = VARIANT_NAMES
    batch_size: int = 256
    hidden: tuple[int, ...] = (256, 256, 256)
    obs_dim: int = 11
    act_dim: int = 3
    dataset_size: int = 1_000_000
    quick: bool = False
    policy_freq: int = Config.policy_freq
    # A LayerNorm after every hidden ReLU of every critic variant (MIMO and the ensemble
    # alike, so the ratios stay like for like). Off: the architectures as the paper compares
    # them. On: the critic MIMO-Q's default preset trains with, whose LayerNorms cost
    # time of their own, so its figures are the rate a user's status line shows.
    critic_layer_norm: bool = False

    def variant_rows(self) -> tuple[tuple[str, str, str], ...]:
        """``(name, critic, batching)`` of the measured variants, in ``VARIANTS`` order."""
        return tuple(v for v in VARIANTS if v[0] in self.variants)


def critic_note(settings: Mapping[str, Any]) -> str:
    """What a report's or figure's title adds about the critics of a run's settings (the
    JSON dict of ``Settings``): nothing for the bare architectures."""
    return " (LayerNorm critics)" if settings.get("critic_layer_norm") else ""


def _whole_periods(steps: int, period: int) -> int:
    """``steps`` rounded up to whole actor periods, so every call does the same work."""
    return -(-int(steps) // period) * period


def resolve(overrides: Mapping[str, Any], quick: bool = False) -> Settings:
    """Settings from the quick / full defaults, with every non-``None`` override applied.
    K = 1 is always in ``ks``: it is the single-network baseline."""
    base = {**(QUICK if quick else FULL)}
    values = {**base, **{k: v for k, v in overrides.items() if v is not None}}
    sections = tuple(values.pop("sections", None) or DEFAULT_SECTIONS)
    unknown = set(sections) - set(SECTIONS)
    if unknown:
        raise ValueError(f"sections: unknown {sorted(unknown)}; known: {SECTIONS}")
    period = Config.policy_freq
    ints = lambda vs: tuple(int(v) for v in vs)
    chunk = _whole_periods(values.pop("chunk"), period)
    dispatch = values.pop("dispatch_steps") or chunk
    algorithms = values.pop("algorithms", None)
    variants = set(values.pop("variants", None) or VARIANT_NAMES) | {BASELINE_VARIANT}
    unknown = variants - set(VARIANT_NAMES)
    if unknown:
        raise ValueError(f"variants: unknown {sorted(unknown)}; known: {VARIANT_NAMES}")
    return Settings(
        variants=tuple(v for v in VARIANT_NAMES if v in variants),
        ks=tuple(sorted(set(ints(values.pop("ks"))) | {1})), chunk=chunk,
        seeds=ints(values.pop("seeds")), argmin_ks=ints(values.pop("argmin_ks")),
        end_to_end_ks=ints(values.pop("end_to_end_ks")),
        seeds_chunk=_whole_periods(values.pop("seeds_chunk") or chunk, period),
        # The throughput section's chunk by default: the loop then runs the executable
        # that section timed, and the difference is the loop's own cost.
        end_to_end_chunk=_whole_periods(values.pop("end_to_end_chunk") or chunk, period),
        dispatch_steps=int(dispatch), sections=sections, quick=quick,
        algorithms=None if algorithms is None else tuple(algorithms),
        hidden=ints(values.pop("hidden", (256, 256, 256))), policy_freq=period,
        seeds_k=int(values.pop("seeds_k", 10)), dispatch_k=int(values.pop("dispatch_k", 1)),
        **values)
