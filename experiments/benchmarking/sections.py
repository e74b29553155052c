"""The comparisons on one agent family: full-update throughput (through the training
path), matmul peak, critic forward, arg-min backward, scan against Python dispatch."""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp

from experiments.benchmarking import profiling
from experiments.benchmarking.fixtures import (TrainPath, build_agent, fresh_state,
                                               variant_config)
from experiments.benchmarking.settings import Settings
from experiments.benchmarking.timing import (Runner, chain, log, measure, ms_summary,
                                             rate_summary, timed_compile)
from mimoq_jax.data.replay import sample_batch
from mimoq_jax.networks import make_critic, split_members, tile_members
from mimoq_jax.seeds import masked_update_n


def variant_agent(settings: Settings, critic: str, batching: str, k: int, **overrides):
    return build_agent(variant_config(settings, critic, batching, k, **overrides),
                       settings.obs_dim, settings.act_dim)


def memory_entry(path: TrainPath, compiled: Any, critic: str, settings: Settings,
                 k: int, num_steps: int) -> dict[str, Any]:
    """Critic parameter bytes against the closed form, and XLA's memory analysis."""
    params = jax.tree.map(lambda x: x[0], path.state.critic_params)
    dims = profiling.layer_dims(settings.obs_dim + settings.act_dim, settings.hidden)
    formula = profiling.critic_param_formula(critic, dims, k, settings.critic_layer_norm)
    itemsize = jax.tree.leaves(params)[0].dtype.itemsize
    param_bytes = profiling.tree_bytes(params)
    return {"critic_param_count": profiling.tree_size(params),
            "critic_param_bytes": param_bytes, "formula_param_count": formula,
            "formula_param_bytes": formula * itemsize,
            "matches_formula": param_bytes == formula * itemsize,
            "xla": profiling.memory_of(compiled),
            "xla_of": f"one seed's chunk of {num_steps} updates"}


def run_throughput(settings: Settings, data: dict) -> list[dict[str, Any]]:
    """Every variant at every K, one seed, through the training path: compile (with XLA's
    FLOPs and memory), then all of them timed interleaved."""
    entries, runners, placed = [], [], None
    for name, critic, batching in settings.variant_rows():
        for k in settings.ks:
            agent = variant_agent(settings, critic, batching, k)
            path = TrainPath(agent, data, placed=placed)
            placed = path.placed
            lowered, compiled, lower_s, compile_s = path.analyse(settings.chunk)
            batch = sample_batch(jax.random.PRNGKey(1), data, agent.config.batch_size)
            actor = jax.jit(agent.actor_step).lower(fresh_state(agent), batch,
                                                     jax.random.PRNGKey(2))
            update_flops, actor_flops = profiling.flops_of(lowered), profiling.flops_of(actor)
            entries.append({
                "variant": name, "critic": critic, "batching": batching, "K": k,
                "batch_size": agent.config.batch_size, "chunk": settings.chunk,
                "strategy": path.runner.strategy, "lower_s": lower_s, "compile_s": compile_s,
                "flops_update_as_counted": update_flops, "flops_actor_step": actor_flops,
                "flops_per_update": profiling.average_update_flops(
                    update_flops, actor_flops, settings.policy_freq),
                "memory": memory_entry(path, compiled, critic, settings, k, settings.chunk)})
            runners.append(path.runner_of(f"{name}/K={k}", settings.chunk))
            log(f"  compiled {name:10s} K={k:<3d} B={agent.config.batch_size:<4d} "
                f"lower {lower_s:5.2f}s compile {compile_s:5.2f}s")
    log(f"  timing {len(runners)} configurations x {settings.repeats} repeats ...")
    measured = measure(runners, settings.repeats, settings.min_time)
    for entry, runner in zip(entries, runners):
        m = measured[runner.name]
        entry.update(ms_per_update=ms_summary(m), updates_per_s=rate_summary(m),
                     warmup_s=m["warmup_s"], calls_per_repeat=m["calls_per_repeat"],
                     seconds_per_update=m["seconds_per_unit"])
    return entries


def add_ratios(entries: list[dict[str, Any]], peak_flops: float | None) -> None:
    """Cost against the single network (the dense net, ensemble K = 1); speed-up of each
    variant over the ensemble at the same K; memory ratios; efficiency."""
    by = {(e["variant"], e["K"]): e for e in entries}
    single = by.get(("ensemble", 1))
    med = lambda e: e and e["ms_per_update"]["median"]
    temp = lambda e: e and e["memory"]["xla"].get("temp_size_in_bytes")
    for e in entries:
        ens = by.get(("ensemble", e["K"]))
        e["cost_vs_single"] = profiling.ratio(med(e), med(single))
        e["speedup_vs_ensemble"] = profiling.ratio(med(ens), med(e))
        e["memory"]["temp_vs_single"] = profiling.ratio(temp(e), temp(single))
        e["memory"]["temp_vs_ensemble"] = profiling.ratio(temp(e), temp(ens))
        e["memory"]["params_vs_single"] = profiling.ratio(
            e["memory"]["critic_param_bytes"],
            single and single["memory"]["critic_param_bytes"])
        flops = e["flops_per_update"]
        e["flops_per_s"] = flops / (med(e) / 1e3) if flops else None
        e["pct_of_matmul_peak"] = (100.0 * profiling.ratio(e["flops_per_s"], peak_flops)
                                   if e["flops_per_s"] and peak_flops else None)


def matmul_peak(settings: Settings, rows: list[int]) -> dict[str, Any]:
    """Best FLOP/s of ``(M, H) @ (H, H)`` products, H the hidden width, for the row counts
    the critic's hidden layers see (B, K B): the machine's reachable peak on these sizes."""
    width, reps = settings.hidden[0], 20
    key = jax.random.PRNGKey(0)
    w = jax.random.normal(key, (width, width), jnp.float32) / math.sqrt(width)

    @jax.jit
    def loop(x, w):
        return jax.lax.fori_loop(0, reps, lambda _, x: jnp.dot(x, w), x), None

    runners, entries = [], []
    for m in sorted(set(rows)):
        x = jax.random.normal(key, (m, width), jnp.float32)
        _, compiled, _, _ = timed_compile(loop, x, w)
        runners.append(Runner(f"M={m}", chain(compiled, x, w), reps))
        entries.append({"rows": m, "flops": profiling.matmul_flops(m, width, width)})
    measured = measure(runners, settings.repeats, settings.min_time / 2)
    for entry, runner in zip(entries, runners):
        entry["ms"] = ms_summary(measured[runner.name])
        entry["flops_per_s"] = entry["flops"] / (entry["ms"]["median"] / 1e3)
    best = max(entries, key=lambda e: e["flops_per_s"])
    return {"sizes": entries, "peak_flops_per_s": best["flops_per_s"],
            "peak_rows": best["rows"], "width": width, "dtype": "float32"}


def run_forward(settings: Settings, data: dict) -> list[dict[str, Any]]:
    """The K-head critic forward alone, as the critic target uses it (tile / ensemble:
    every head on the B rows; split: each head on its B / K), ``reps`` chained per call."""
    reps, entries, runners = 10, [], []
    for name, critic_kind, batching in settings.variant_rows():
        for k in settings.ks:
            config = variant_config(settings, critic_kind, batching, k)
            critic = make_critic(critic_kind, settings.hidden, k, config.critic_layer_norm)
            b = config.batch_size
            members = split_members if batching == "split" else tile_members
            obs, act = data["observations"][:b], data["actions"][:b]
            params = jax.jit(critic.init)(jax.random.PRNGKey(0), members(obs, k),
                                          members(act, k))

            def loop(carry, params, obs, act, critic=critic, members=members, k=k):
                def body(_, c):  # c feeds back so no product can be hoisted out
                    return 1e-6 * jnp.mean(critic.apply(params, members(obs + c, k),
                                                        members(act, k)))
                return jax.lax.fori_loop(0, reps, body, carry), None

            carry = jnp.zeros((), jnp.float32)
            _, compiled, _, compile_s = timed_compile(jax.jit(loop), carry, params, obs, act)
            runners.append(Runner(f"{name}/K={k}", chain(compiled, carry, params, obs, act),
                                  reps))
            entries.append({"variant": name, "K": k, "batch_size": b, "compile_s": compile_s})
    measured = measure(runners, settings.repeats, settings.min_time / 2)
    for entry, runner in zip(entries, runners):
        entry["ms_per_forward"] = ms_summary(measured[runner.name])
    single = next((e["ms_per_forward"]["median"] for e in entries
                   if (e["variant"], e["K"]) == ("ensemble", 1)), None)
    for entry in entries:
        entry["cost_vs_single"] = profiling.ratio(entry["ms_per_forward"]["median"], single)
    return entries


def run_argmin(settings: Settings, data: dict) -> list[dict[str, Any]]:
    """The actor + alpha step of MIMO tile with the arg-min-only backward against the plain
    ``jnp.min`` backward, ``chunk`` steps per call on one fixed batch."""
    entries, runners = [], []
    for k in settings.argmin_ks:
        for argmin in (True, False):
            agent = variant_agent(settings, "mimo", "tile", k, argmin_backward=argmin)
            batch = sample_batch(jax.random.PRNGKey(1), data, agent.config.batch_size)
            keys = jax.random.split(jax.random.PRNGKey(2), settings.chunk)

            def steps(state, batch, keys, agent=agent):
                return jax.lax.scan(lambda s, key: (agent.actor_step(s, batch, key)[0], None),
                                    state, keys)

            state = fresh_state(agent)
            _, compiled, _, compile_s = timed_compile(jax.jit(steps), state, batch, keys)
            backward = "argmin" if argmin else "plain_min"
            runners.append(Runner(f"K={k}/{backward}", chain(compiled, state, batch, keys),
                                  settings.chunk))
            entries.append({"K": k, "backward": backward, "compile_s": compile_s})
    measured = measure(runners, settings.repeats, settings.min_time)
    for entry, runner in zip(entries, runners):
        entry["ms_per_actor_step"] = ms_summary(measured[runner.name])
    out = []
    for k in settings.argmin_ks:
        pair = {e["backward"]: e for e in entries if e["K"] == k}
        out.append({"K": k, "argmin": pair["argmin"], "plain_min": pair["plain_min"],
                    "bound": argmin_speedup_bound(k),
                    "speedup": profiling.ratio(pair["plain_min"]["ms_per_actor_step"]["median"],
                                               pair["argmin"]["ms_per_actor_step"]["median"])})
    return out


def argmin_speedup_bound(num_members: int) -> float:
    """What the arg-min backward can gain at most: the plain path pays a K-head forward and
    a K-head input backward (about 2 passes), the arg-min one the forward and one member's
    forward and backward (about 1 + 3/K): ``2 / (1 + 3 / K)``."""
    return 2.0 / (1.0 + 3.0 / num_members)


def run_dispatch(settings: Settings, data: dict) -> dict[str, Any]:
    """One chunk call of D updates against D Python-level calls of a jitted chunk of one
    update (the same sample-then-update step), waited for at the end."""
    k, d = settings.dispatch_k, settings.dispatch_steps
    agent = variant_agent(settings, "mimo", "tile", k)
    scan = jax.jit(lambda s, data: masked_update_n(agent, s, data, d, d))
    one = jax.jit(lambda s, data: masked_update_n(agent, s, data, 1, 1))
    _, compiled_scan, _, scan_compile_s = timed_compile(scan, fresh_state(agent), data)
    _, compiled_one, _, one_compile_s = timed_compile(one, fresh_state(agent), data)
    holder = [fresh_state(agent, 1)]

    def python_loop():
        state = holder[0]
        for _ in range(d):
            state = compiled_one(state, data)[0]
        holder[0] = jax.block_until_ready(state)

    runners = [Runner("chunk", chain(compiled_scan, fresh_state(agent), data), d),
               Runner("python_loop", python_loop, d)]
    measured = measure(runners, max(1, min(settings.repeats, 3)), 0.0)
    scan_rate, loop_rate = (rate_summary(measured["chunk"]),
                            rate_summary(measured["python_loop"]))
    return {"variant": "mimo-tile", "K": k, "steps": d, "scan_compile_s": scan_compile_s,
            "step_compile_s": one_compile_s, "chunk_updates_per_s": scan_rate,
            "python_loop_updates_per_s": loop_rate,
            "speedup": profiling.ratio(scan_rate["median"], loop_rate["median"]),
            "overhead_us_per_python_call": 1e6 / loop_rate["median"]
            - 1e6 / scan_rate["median"]}
