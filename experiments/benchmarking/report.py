"""The results as printed tables, a figure and JSON-safe data."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from experiments.benchmarking.seed_candidates import CANDIDATES
from experiments.benchmarking.settings import critic_note


def _fmt(value, spec=".2f", missing="-"):
    return missing if value is None else format(value, spec)


def _mmm(summary, spec=".2f"):
    return f"{summary['median']:{spec}} [{summary['min']:{spec}}, {summary['max']:{spec}}]"


def _mib(n):
    return None if n is None else n / 2**20


def _header(results: dict[str, Any]) -> list[str]:
    p, s = results["platform"], results["settings"]
    start = (p.get("load_average_start") or [None])[0]
    end = (results.get("load_average_end") or [None])[0]
    return [f"platform: {p['backend']} / {p['device_kind']} x{p['device_count']}, "
            f"{p['threads_available']} threads ({p['cpu_model']}), jax "
            f"{p['versions']['jax']}; load average {_fmt(start)} -> {_fmt(end)}",
            f"shapes: batch {s['batch_size']}, nets {'x'.join(map(str, s['hidden']))}"
            f"{critic_note(s)}, obs "
            f"{s['obs_dim']} / act {s['act_dim']}, {s['dataset_size']:,} dataset rows on "
            f"device; median [min, max] of {s['repeats']} repeats, interleaved"]


def _throughput(results: dict[str, Any]) -> list[str]:
    entries = results.get("throughput") or []
    if not entries:
        return []
    lines = ["", "== full update through the training path (SeedRunner.chunk on a seeded "
             "state, one seed; ms/update; x single = against the dense net, ensemble K=1; "
             "speed-up = ensemble / this at the same K)",
             f"{'variant':10s} {'K':>3s} {'B':>4s} {'ms/update':>24s} {'upd/s':>7s} "
             f"{'x single':>8s} {'speed-up':>8s} {'GFLOP/s':>8s} {'% peak':>6s} "
             f"{'compile s':>9s}"]
    for e in entries:
        lines.append(
            f"{e['variant']:10s} {e['K']:>3d} {e['batch_size']:>4d} "
            f"{_mmm(e['ms_per_update']):>24s} {e['updates_per_s']['median']:>7.1f} "
            f"{_fmt(e['cost_vs_single']):>8s} {_fmt(e['speedup_vs_ensemble']):>8s} "
            f"{_fmt(e['flops_per_s'] and e['flops_per_s'] / 1e9, '.1f'):>8s} "
            f"{_fmt(e['pct_of_matmul_peak'], '.1f'):>6s} {e['compile_s']:>9.2f}")
    peak = results.get("matmul_peak")
    if peak:
        lines += ["", f"== matmul peak: {peak['peak_flops_per_s'] / 1e9:.1f} GFLOP/s (best "
                  f"jnp.dot (M, H) @ (H, H), M = "
                  f"{', '.join(str(z['rows']) for z in peak['sizes'])}; best at M = "
                  f"{peak['peak_rows']})"]
    lines += ["", "== memory (critic parameter bytes; XLA memory analysis of one seed's "
              "chunk, MiB; peak includes the train state and the on-device dataset)",
              f"{'variant':10s} {'K':>3s} {'param B':>10s} {'formula':>10s} {'ok':>3s} "
              f"{'temp MiB':>9s} {'peak MiB':>9s} {'temp x1':>8s} {'temp/ens':>8s}"]
    for e in entries:
        m = e["memory"]
        lines.append(f"{e['variant']:10s} {e['K']:>3d} {m['critic_param_bytes']:>10d} "
                     f"{m['formula_param_bytes']:>10d} "
                     f"{'yes' if m['matches_formula'] else 'NO':>3s} "
                     f"{_fmt(_mib(m['xla'].get('temp_size_in_bytes'))):>9s} "
                     f"{_fmt(_mib(m['xla'].get('peak_memory_in_bytes'))):>9s} "
                     f"{_fmt(m['temp_vs_single']):>8s} {_fmt(m['temp_vs_ensemble']):>8s}")
    return lines


def _end_to_end(results: dict[str, Any]) -> list[str]:
    rows = results.get("end_to_end") or []
    if not rows:
        return []
    lines = ["", "== end to end: the training loop itself, one seed, evaluation off "
             "(ms/update from its status lines; loop / bench = against the full-update row)"]
    for e in rows:
        lines.append(f"{e['variant']:10s} K={e['K']:<3d} loop {_fmt(e['ms_per_update']):>7s}"
                     f" ms ({_fmt(e['updates_per_s'], '.1f')} upd/s over {e['steps']} "
                     f"steps)   bench {_fmt(e['throughput_ms_per_update']):>7s} ms   "
                     f"loop / bench {_fmt(e['loop_over_throughput'])}")
    return lines


def _seeds(results: dict[str, Any]) -> list[str]:
    seeds = results.get("seeds")
    if not seeds:
        return []
    lines = ["", f"== seeds, MIMO tile K={seeds['K']}, {seeds['devices']} device(s): ratio = "
             f"updates/s over S x one un-vmapped seed on one device "
             f"({seeds['single_ms_per_update']:.2f} ms/update); >= 1 pays"]
    names = list(CANDIDATES)
    counts = sorted({row["S"] for row in seeds["rows"]})
    by = {(row["candidate"], row["S"]): row for row in seeds["rows"]}
    lines.append(f"{'candidate':18s} " + " ".join(f"{'S=' + str(s):>18s}" for s in counts))
    for name in names:
        cells = []
        for s in counts:
            row = by.get((name, s))
            cells.append("-" if row is None else
                         f"{row['ms_per_seed_update']:.1f} ms {row['ratio']:.2f}x")
        lines.append(f"{name:18s} " + " ".join(f"{c:>18s}" for c in cells))
    lines += [f"   {name}: {what}" for name, what in CANDIDATES.items()]
    return lines


def _algorithms(results: dict[str, Any]) -> list[str]:
    algos = results.get("algorithms")
    if not algos:
        return []
    paper = algos["paper_ratios"]
    lines = ["", f"== Table 3 on this machine: each algorithm at its published settings on "
             f"<env>-{algos['dataset_kind']} shapes, one seed, {algos['steps_per_call']} "
             "steps per call (ms per gradient step; XLA peak memory of the update; ratios "
             "to MIMO-Q beside the paper's, hopper-medium on a V100)",
             f"{'env':12s} {'algo':6s} {'N':>3s} {'ms/step':>24s} {'x MIMO-Q':>8s} "
             f"{'paper x':>7s} {'peak MiB':>9s} {'x MIMO-Q':>8s} {'paper x':>7s}"]
    for e in algos["entries"]:
        p = paper.get(e["algo"], {})
        lines.append(f"{e['env']:12s} {e['algo']:6s} {e['num_members']:>3d} "
                     f"{_mmm(e['ms_per_step']):>24s} {_fmt(e['time_vs_mimoq']):>8s} "
                     f"{_fmt(p.get('time')):>7s} {_fmt(_mib(e['peak_bytes']), '.1f'):>9s} "
                     f"{_fmt(e['memory_vs_mimoq']):>8s} {_fmt(p.get('memory')):>7s}")
    return lines


def format_report(results: dict[str, Any]) -> str:
    """The printed tables: one per section, then the targets."""
    lines = _header(results) + _throughput(results) + _end_to_end(results)
    forward = results.get("forward")
    if forward:
        lines += ["", "== critic forward, K heads (ms; x single = against the dense net, K=1)"]
        lines += [f"{e['variant']:10s} K={e['K']:<3d} {_mmm(e['ms_per_forward'], '.3f'):>28s}"
                  f"  x single {_fmt(e['cost_vs_single'])}" for e in forward]
    for row in results.get("argmin") or []:
        lines += ["", "== actor + alpha step, MIMO tile (ms/step)"] if row is (
            results["argmin"][0]) else []
        lines.append(f"K={row['K']:<3d} arg-min backward {_mmm(row['argmin']['ms_per_actor_step'])}"
                     f"   plain jnp.min {_mmm(row['plain_min']['ms_per_actor_step'])}"
                     f"   speed-up {_fmt(row['speedup'])}x (bound {row['bound']:.2f}x)")
    lines += _seeds(results)
    d = results.get("dispatch")
    if d:
        lines += ["", f"== dispatch, MIMO tile K={d['K']}: {d['steps']} updates (updates/s)",
                  f"one chunk {_mmm(d['chunk_updates_per_s'], '.1f')}   "
                  f"{d['steps']} chunks of one "
                  f"{_mmm(d['python_loop_updates_per_s'], '.1f')}   speed-up "
                  f"{_fmt(d['speedup'])}x   overhead "
                  f"{_fmt(d['overhead_us_per_python_call'], '.0f')} us/call"]
    lines += _algorithms(results)
    lines += ["", "== targets for this CPU"]
    for t in results.get("targets", []):
        value = t["value"]
        shown = _fmt(value, ".3g") if isinstance(value, (int, float)) or value is None else ""
        lines.append(f"[{t['status']:4s}] {t['description']}" + (f": {shown}" if shown else ""))
        if isinstance(value, dict) and t["status"] == "MISS":
            lines.append(f"        {str(value)[:200]}")
    lines.append(f"\nelapsed {results['elapsed_s']:.0f} s")
    return "\n".join(lines)


def to_jsonable(obj: Any) -> Any:
    """Plain JSON types: dict keys as strings, NumPy scalars as Python ones, NaN as None."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        obj = float(obj)
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
