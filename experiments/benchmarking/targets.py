"""The speed targets for this CPU, each PASS / MISS from the run's own figures, or SKIP
where the run did not measure it."""

from __future__ import annotations

from typing import Any

SPLIT_K10_MS = 8.0
LOOP_AGREEMENT = 0.10  # the training loop within 10 % of the throughput figure
SEED_RATIO_MIN = 1.0  # S seeds cost at most S x one un-vmapped seed
ONE_SEED_TOLERANCE = 0.95  # one seed through the seed runner ~ one unvmapped update
DEFAULT_SEED_CANDIDATE = "per_seed_all"


def _target(name: str, description: str, value: Any, threshold: Any,
            passed: bool | None) -> dict[str, Any]:
    status = "SKIP" if passed is None else ("PASS" if passed else "MISS")
    return {"name": name, "description": description, "value": value,
            "threshold": threshold, "status": status}


def evaluate_targets(results: dict[str, Any]) -> list[dict[str, Any]]:
    """Every target that the sections in ``results`` can decide."""
    entries = results.get("throughput") or []
    by = {(e["variant"], e["K"]): e["ms_per_update"]["median"] for e in entries}
    loop = {(e["variant"], e["K"]): e for e in results.get("end_to_end") or []}
    out = []

    t = by.get(("mimo-split", 10))
    out.append(_target("split_k10_ms", "full MIMO update, split, K = 10: at most 8 ms", t,
                       SPLIT_K10_MS, None if t is None else t <= SPLIT_K10_MS))

    pairs = {k: (by[("mimo-tile", k)], by[("ensemble", k)]) for v, k in by
             if v == "mimo-tile" and ("ensemble", k) in by}
    slower = sorted(k for k, (a, b) in pairs.items() if a > b)
    out.append(_target("tile_not_slower_than_ensemble",
                       "MIMO tile no slower than the ensemble at every K (K = 1: one dense net)",
                       {"slower_at_K": slower,
                        "tile_over_ensemble": {k: a / b for k, (a, b) in pairs.items()}},
                       1.0, None if not pairs else not slower))

    e = loop.get(("mimo-tile", 10))
    r = e and e["loop_over_throughput"]
    out.append(_target("loop_agrees_k10", "training loop, tile, K = 10: within 10 % of the "
                       "throughput figure", r, LOOP_AGREEMENT,
                       None if r is None else abs(r - 1.0) <= LOOP_AGREEMENT))
    loop_pairs = {k: (loop[("mimo-tile", k)]["ms_per_update"],
                      loop[("ensemble", k)]["ms_per_update"])
                  for v, k in loop if v == "mimo-tile" and ("ensemble", k) in loop
                  and loop[("mimo-tile", k)]["ms_per_update"] is not None
                  and loop[("ensemble", k)]["ms_per_update"] is not None}
    slower = sorted(k for k, (a, b) in loop_pairs.items() if a > b)
    out.append(_target("loop_tile_not_slower_than_ensemble",
                       "training loop: MIMO tile no slower than the ensemble at every K",
                       {"slower_at_K": slower,
                        "tile_over_ensemble": {k: a / b for k, (a, b) in loop_pairs.items()}},
                       1.0, None if not loop_pairs else not slower))

    seeds = {(row["candidate"], row["S"]): row["ratio"]
             for row in (results.get("seeds") or {}).get("rows", [])}
    one = seeds.get((DEFAULT_SEED_CANDIDATE, 1))
    out.append(_target("one_seed_as_unvmapped", "1 seed through the default seed path: "
                       "at least 0.95x an unvmapped update", one, ONE_SEED_TOLERANCE,
                       None if one is None else one >= ONE_SEED_TOLERANCE))
    for s in (4, 8):
        ratio = seeds.get((DEFAULT_SEED_CANDIDATE, s))
        out.append(_target(f"seeds{s}_pay", f"{s} seeds through the default seed path: at "
                           f"least {s} x one seed's updates/s", ratio, SEED_RATIO_MIN,
                           None if ratio is None else ratio >= SEED_RATIO_MIN))

    argmin = {row["K"]: row for row in results.get("argmin") or []}
    row = argmin.get(10)
    out.append(_target("argmin_k10_near_bound", "actor step, K = 10: arg-min backward gains "
                       "at least 80 % of its bound 2 / (1 + 3/K) over plain jnp.min",
                       row and row["speedup"], row and 0.8 * row["bound"],
                       None if row is None else row["speedup"] >= 0.8 * row["bound"]))

    matches = {f"{e['variant']}/K={e['K']}": e["memory"]["matches_formula"] for e in entries}
    out.append(_target("param_bytes_formula", "critic parameter bytes exactly as the "
                       "formulas say", matches, None,
                       None if not matches else all(matches.values())))
    return out
