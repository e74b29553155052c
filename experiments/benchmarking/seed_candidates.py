"""Seeds on this backend: every way of running S seeds in one process, side by side,
against S times one un-vmapped seed on one device."""

from __future__ import annotations

from typing import Any

import jax

from mimoq_jax import profiling
from mimoq_jax.benchmarking.fixtures import TrainPath
from mimoq_jax.benchmarking.settings import Settings
from mimoq_jax.benchmarking.timing import Runner, chain, log, measure, rate_summary

# name -> what it is (the seed axis is vmapped, mapped, or left to separate calls)
CANDIDATES = {
    "vmap_1dev": "jax.vmap over seeds, one device",
    "lax_map_1dev": "lax.map over seeds (un-vmapped body), one device",
    "per_seed_1dev": "SeedRunner per_seed: one un-vmapped call per seed, one device",
    "per_seed_all": "SeedRunner per_seed: one un-vmapped call per seed, dealt over every "
                    "device (the CPU default)",
    "sharded_vmap_all": "jax.vmap over seeds, seed axis sharded over every device",
}


def lax_map_update_n(agent, num_steps: int):
    """``update_n`` of every seed as a ``lax.map`` over the seed axis: each seed's body is
    the un-vmapped ``agent.update_n`` (plain GEMMs), one seed after another in one call.
    ``agent`` is anything with ``update_n(state, data, n)`` (the loop's chunked agent)."""

    def fn(state, data):
        step = state.step

        def one(row):
            new, metrics = agent.update_n(row.replace(step=step), data, num_steps)
            return new.replace(step=None), metrics

        rows, metrics = jax.lax.map(one, state.replace(step=None))
        return rows.replace(step=step + num_steps), metrics

    return jax.jit(fn)


def _candidate(name: str, agent, data: dict, num_seeds: int, n: int, devices: list,
               placed: dict) -> Runner | None:
    one = devices[:1]
    if name == "vmap_1dev":
        return TrainPath(agent, data, num_seeds, "vmap", one, placed["one"]).runner_of(
            name, n, diagnostics=False)
    if name == "per_seed_1dev":
        return TrainPath(agent, data, num_seeds, "per_seed", one, [placed["one"]]
                         ).runner_of(name, n, diagnostics=False)
    if name == "per_seed_all":
        return TrainPath(agent, data, num_seeds, "per_seed", devices, placed["each"]
                         ).runner_of(name, n, diagnostics=False)
    if name == "sharded_vmap_all":
        if len(devices) < 2 or num_seeds % len(devices):
            return None
        return TrainPath(agent, data, num_seeds, "vmap", devices, shard=True).runner_of(
            name, n, diagnostics=False)
    if name == "lax_map_1dev":
        path = TrainPath(agent, data, num_seeds, "vmap", one, placed["one"])
        return Runner(name, chain(lax_map_update_n(path.chunked, n), path.state,
                                  path.call_data(n)), n * num_seeds)
    raise ValueError(f"unknown seed candidate {name!r}")


def run_seeds(settings: Settings, agent, data: dict) -> dict[str, Any]:
    """Every candidate at every S, timed interleaved; ``ratio`` = updates/s of the
    candidate over one un-vmapped seed's on one device (>= 1: the S seeds cost at most S
    times one seed)."""
    devices = jax.local_devices()
    placed = {"one": jax.device_put(data, devices[0]),
              "each": [jax.device_put(data, d) for d in devices]}
    n = settings.seeds_chunk
    runners = [TrainPath(agent, data, 1, "per_seed", devices[:1], [placed["one"]]
                         ).runner_of("single", n, diagnostics=False)]
    rows = []
    for s in settings.seeds:
        for name in CANDIDATES:
            runner = _candidate(name, agent, data, s, n, devices, placed)
            if runner is not None:
                runner.name = f"{name}/S={s}"
                runners.append(runner)
                rows.append({"candidate": name, "S": s})
        log(f"  built the candidates for S={s}")
    log(f"  timing {len(runners)} seed runners ...")
    measured = measure(runners, settings.repeats, settings.min_time)
    single = rate_summary(measured["single"])
    for row in rows:
        rate = rate_summary(measured[f"{row['candidate']}/S={row['S']}"])
        row["updates_per_s"] = rate
        row["ms_per_seed_update"] = 1e3 / rate["median"]
        row["ratio"] = profiling.ratio(rate["median"], single["median"])
        row["warmup_s"] = measured[f"{row['candidate']}/S={row['S']}"]["warmup_s"]
    return {"variant": "mimo-tile", "K": agent.config.num_members,
            "updates_per_seed_per_call": n, "devices": len(devices),
            "single_updates_per_s": single, "single_ms_per_update": 1e3 / single["median"],
            "candidates": CANDIDATES, "rows": rows}
