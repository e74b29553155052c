r"""Is MIMO-Q as cheap as one network? Jit throughput, cost against K, memory, seeds.

    python -m experiments.benchmark --quick --json=/tmp/bench.json --plot=/tmp/bench.png
    python -m experiments.benchmark --json=bench.json --plot=bench.png      # full (~20 min CPU)

Everything is measured in the same run, on whatever JAX backend is present, as a ratio
against a baseline measured alongside it, plus the absolute figure:

* throughput  full updates (critic step + lazy actor / alpha step + Polyak), timed as
              ``update_n`` over ``--chunk`` updates per call, for MIMO ``tile``, MIMO
              ``split`` and the naive ``ensemble`` at each K; cost against the single
              network (the dense ensemble at K = 1) and speed-up of MIMO over the ensemble.
* efficiency  XLA's FLOPs of the update / its time, as % of the best ``jnp.dot`` FLOP/s of
              the same sizes measured in this run.
* memory      critic parameter bytes against the closed forms, and XLA's memory analysis
              (temporary / peak bytes) of the compiled update.
* forward     the critic's K-head forward alone (what the paper's Figure plots).
* argmin      the actor step with the arg-min-only backward against plain ``jnp.min``.
* seeds       S seeds vmapped in one process against S single-seed runs one after another.
* dispatch    one ``update_n`` of D updates against D Python-level calls of a jitted update.

Warm-up is excluded and compile time reported separately. Each figure is the median over
``--repeats`` repeats (min and max shown); the programs being compared run interleaved, one
repeat of each in turn, so that a load change on a shared machine hits all of them alike.
Synthetic data of HalfCheetah shapes (obs 17, act 6) stands in for a dataset: speed does
not depend on the values.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.metadata
import json
import math
import os
import platform
import sys
import time
from typing import Any, Callable, Sequence

from absl import app, flags
import jax
import jax.numpy as jnp
import numpy as np

from mimoq_jax import profiling, seeds as seeds_lib
from mimoq_jax.agent import MIMOQ
from mimoq_jax.config import Config
from mimoq_jax.data.replay import sample_batch

FLAGS = flags.FLAGS
flags.DEFINE_bool("quick", False, "A subset (K = 1, 10; S = 8; fewer repeats and steps): "
                  "about 2 minutes on a 2-thread CPU.")
flags.DEFINE_string("json", None, "Write every figure to this JSON file.")
flags.DEFINE_string("plot", None, "Write the cost-against-K figure to this PNG file.")
flags.DEFINE_list("ks", None, "Ensemble sizes K (default 1,2,5,10,20,50; quick 1,10). "
                  "K = 1 is always added: it is the single-network baseline.")
flags.DEFINE_integer("repeats", None, "Timed repeats per figure (default 5; quick 3).")
flags.DEFINE_integer("chunk", None, "Updates per update_n call in the throughput and seeds "
                     "timings, and actor steps per call (default 50; quick 10).")
flags.DEFINE_float("min_time", None, "Each timed repeat makes enough calls to last at least "
                   "this many seconds (default 1.0; quick 0.2).")
flags.DEFINE_list("seeds", None, "Seed counts S to vmap (default 1,4,8; quick 8).")
flags.DEFINE_integer("seeds_k", 10, "K of the MIMO tile agent in the seeds comparison.")
flags.DEFINE_integer("seeds_chunk", None, "Updates per seed per call in the seeds "
                     "comparison (default 20; quick 2).")
flags.DEFINE_list("argmin_ks", None, "K for the arg-min backward comparison "
                  "(default 10,50; quick 10).")
flags.DEFINE_integer("dispatch_steps", None, "D: updates in one update_n call against D "
                     "Python calls (default 1000; quick: --chunk).")
flags.DEFINE_integer("dispatch_k", 1, "K of the MIMO tile agent in the dispatch comparison "
                     "(the cheapest update, where dispatch weighs most).")
flags.DEFINE_list("sections", ["throughput", "forward", "argmin", "seeds", "dispatch"],
                  "Which comparisons to run (memory and efficiency come with throughput).")
flags.DEFINE_integer("batch_size", 256, "Mini-batch B (split rounds it to a multiple of K).")
flags.DEFINE_list("hidden", ["256", "256", "256"], "Hidden widths of critic and actor.")
flags.DEFINE_integer("obs_dim", 17, "Observation size (HalfCheetah: 17).")
flags.DEFINE_integer("act_dim", 6, "Action size (HalfCheetah: 6).")
flags.DEFINE_integer("dataset_size", 200_000, "Rows of the synthetic on-device dataset.")

FULL = {"ks": (1, 2, 5, 10, 20, 50), "repeats": 5, "chunk": 50, "min_time": 1.0,
        "seeds": (1, 4, 8), "seeds_chunk": 20, "argmin_ks": (10, 50),
        "dispatch_steps": 1000}
# Quick reuses the throughput section's compiled update_n for the dispatch comparison
# (dispatch_steps left to --chunk): compiling dominates a short run on a CPU.
QUICK = {"ks": (1, 10), "repeats": 3, "chunk": 10, "min_time": 0.2,
         "seeds": (8,), "seeds_chunk": 2, "argmin_ks": (10,), "dispatch_steps": None}
SECTIONS = ("throughput", "forward", "argmin", "seeds", "dispatch")

# name, critic, batching
VARIANTS = (("mimo-tile", "mimo", "tile"), ("mimo-split", "mimo", "split"),
            ("ensemble", "ensemble", "tile"))

# Milliseconds per update of other code bases, NOT measured by this program.
REFERENCE_ELSEWHERE = {
    "note": "measured elsewhere on the same kind of machine (issue #4): 2 CPU threads, "
            "batch 256, 3x256 nets, HalfCheetah shapes; PyTorch code bases",
    "ms_per_update": {
        "CORL SAC-N": {2: 13.0, 10: 42.0, 50: 200.0},
        "CORL EDAC": {2: 19.0, 10: 70.0},
        "PBRL": {10: 500.0},
    },
}

# Targets the issue sets for this CPU (checked, PASS / MISS / SKIP, in every run).
TARGET_SPLIT_K10_MS = 8.0
TARGET_TILE_K10_MS = 28.0
TARGET_PCT_OF_PEAK_K10 = 60.0
TARGET_ARGMIN_SPEEDUP_K10 = 2.0
TARGET_TEMP_BYTES_FRACTION_K50 = 0.5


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
    sections: tuple[str, ...]
    batch_size: int = 256
    hidden: tuple[int, ...] = (256, 256, 256)
    obs_dim: int = 17
    act_dim: int = 6
    dataset_size: int = 200_000
    quick: bool = False
    policy_freq: int = Config.policy_freq


def settings_from_flags() -> Settings:
    """Flags over the quick / full defaults."""
    base = QUICK if FLAGS.quick else FULL
    pick = lambda name: base[name] if getattr(FLAGS, name) is None else getattr(FLAGS, name)
    ints = lambda values: tuple(int(v) for v in values)
    ks = tuple(sorted(set(ints(pick("ks"))) | {1}))
    chunk = int(pick("chunk"))
    policy_freq = Config.policy_freq
    chunk = -(-chunk // policy_freq) * policy_freq  # whole actor periods per call
    seeds_chunk = pick("seeds_chunk") or chunk
    seeds_chunk = -(-int(seeds_chunk) // policy_freq) * policy_freq
    sections = tuple(s.strip() for s in FLAGS.sections)
    unknown = set(sections) - set(SECTIONS)
    if unknown:
        raise app.UsageError(f"unknown --sections {sorted(unknown)}; known: {SECTIONS}")
    return Settings(ks=ks, repeats=int(pick("repeats")), chunk=chunk,
                    min_time=float(pick("min_time")), seeds=ints(pick("seeds")),
                    seeds_k=FLAGS.seeds_k, seeds_chunk=seeds_chunk,
                    argmin_ks=ints(pick("argmin_ks")),
                    dispatch_steps=int(pick("dispatch_steps") or chunk),
                    dispatch_k=FLAGS.dispatch_k,
                    sections=sections, batch_size=FLAGS.batch_size,
                    hidden=ints(FLAGS.hidden), obs_dim=FLAGS.obs_dim,
                    act_dim=FLAGS.act_dim, dataset_size=FLAGS.dataset_size,
                    quick=FLAGS.quick, policy_freq=policy_freq)


# ---------------------------------------------------------------------------- set-up
def platform_info() -> dict[str, Any]:
    """Backend, device, versions and threads: what a figure from this run depends on."""
    device = jax.devices()[0]
    versions = {}
    for package in ("jax", "jaxlib", "flax", "optax", "numpy"):
        try:
            versions[package] = importlib.metadata.version(package)
        except importlib.metadata.PackageNotFoundError:
            versions[package] = None
    cpu_model = platform.processor() or None
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu_model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        threads = len(os.sched_getaffinity(0))
    except AttributeError:
        threads = os.cpu_count()
    return {"backend": jax.default_backend(), "device_kind": device.device_kind,
            "device_count": jax.device_count(), "versions": versions,
            "python": sys.version.split()[0], "cpu_model": cpu_model,
            "cpu_count": os.cpu_count(), "threads_available": threads,
            "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "load_average_start": list(os.getloadavg()) if hasattr(os, "getloadavg")
            else None}


def synthetic_data(settings: Settings, seed: int = 0) -> dict[str, jax.Array]:
    """A device-resident dataset with the batch keys: normal observations and rewards,
    uniform actions in (-1, 1), no terminals (HalfCheetah has none)."""
    rng = np.random.default_rng(seed)
    n, o, a = settings.dataset_size, settings.obs_dim, settings.act_dim
    arrays = {"observations": rng.normal(size=(n, o)),
              "actions": rng.uniform(-1.0, 1.0, size=(n, a)),
              "rewards": rng.normal(size=(n,)),
              "next_observations": rng.normal(size=(n, o)),
              "terminals": np.zeros((n,))}
    return {k: jnp.asarray(v, jnp.float32) for k, v in arrays.items()}


def make_agent(settings: Settings, critic: str, batching: str, k: int,
               argmin_backward: bool = True) -> MIMOQ:
    """The agent of one benchmark configuration (``split`` rounds B to a multiple of K)."""
    batch = (profiling.split_batch_size(settings.batch_size, k) if batching == "split"
             else settings.batch_size)
    config = Config(critic=critic, num_members=k, batching=batching, batch_size=batch,
                    hidden_dims=settings.hidden, actor_hidden_dims=settings.hidden,
                    argmin_backward=argmin_backward, policy_freq=settings.policy_freq)
    return MIMOQ(config, settings.obs_dim, settings.act_dim)


@functools.lru_cache(maxsize=None)
def _jitted_init(agent: MIMOQ) -> Callable:
    # One jitted init per (hashable) agent: a fresh jax.jit(agent.init) would recompile.
    return jax.jit(agent.init)


def fresh_state(agent: MIMOQ, seed: int = 0):
    """A state whose leaves are distinct buffers (``init`` shares the critic's arrays with
    the target critic, which a donating call refuses)."""
    return _jitted_init(agent)(jax.random.PRNGKey(seed))


def timed_compile(fn: Callable, *args) -> tuple[Any, Any, float, float]:
    """``(lowered, compiled, lower_s, compile_s)`` of ``fn`` for these arguments."""
    t0 = time.perf_counter()
    lowered = fn.lower(*args)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    return lowered, compiled, t1 - t0, time.perf_counter() - t1


def log(message: str) -> None:
    print(message, flush=True)


# ------------------------------------------------------------------------- timing
class Runner:
    """Something to time: ``call()`` does ``units`` units of work and blocks until done."""

    def __init__(self, name: str, call: Callable[[], None], units: int):
        self.name, self.call, self.units = name, call, units


def chain(compiled: Callable, state: Any, *args: Any) -> Callable[[], None]:
    """``call()`` that runs ``state = compiled(state, *args)[0]`` and waits for it."""
    holder = [state]

    def call():
        holder[0] = compiled(holder[0], *args)[0]
        jax.block_until_ready(holder[0])

    return call


def measure(runners: Sequence[Runner], repeats: int, min_time: float
            ) -> dict[str, dict[str, Any]]:
    """Seconds per unit of each runner: one warm-up call each (excluded), then ``repeats``
    rounds in which each runner in turn makes enough calls to last ``min_time``."""
    warm, calls = {}, {}
    for r in runners:
        t0 = time.perf_counter()
        r.call()
        warm[r.name] = time.perf_counter() - t0
        calls[r.name] = max(1, math.ceil(min_time / max(warm[r.name], 1e-9)))
    per_unit = {r.name: [] for r in runners}
    start = time.perf_counter()
    for repeat in range(repeats):
        for r in runners:
            t0 = time.perf_counter()
            for _ in range(calls[r.name]):
                r.call()
            per_unit[r.name].append((time.perf_counter() - t0) / (calls[r.name] * r.units))
        if len(runners) > 2:
            log(f"    repeat {repeat + 1}/{repeats} done ({time.perf_counter() - start:.0f} s)")
    return {r.name: {"seconds_per_unit": per_unit[r.name], "warmup_s": warm[r.name],
                     "calls_per_repeat": calls[r.name], "units_per_call": r.units}
            for r in runners}


def timing_summary(measured: dict[str, Any], scale: float = 1e3) -> dict[str, Any]:
    """``median / min / max`` of seconds per unit, times ``scale`` (ms by default)."""
    return profiling.summarize([t * scale for t in measured["seconds_per_unit"]])


def rate_summary(measured: dict[str, Any]) -> dict[str, Any]:
    """Units per second: median / min / max of ``1 / (seconds per unit)``."""
    return profiling.summarize([1.0 / t for t in measured["seconds_per_unit"]])


# -------------------------------------------------------------- matmul peak
def matmul_peak(settings: Settings, rows: Sequence[int]) -> dict[str, Any]:
    """Best FLOP/s of ``(M, H) @ (H, H)`` products, H the hidden width, for the row counts
    the critic's hidden layers see (B, K B): the machine's reachable peak on these sizes.
    Each call chains ``reps`` dependent products inside one jitted loop."""
    width = settings.hidden[0]
    reps = 20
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
        entries.append({"rows": m, "inner": width, "cols": width,
                        "flops": profiling.matmul_flops(m, width, width)})
    measured = measure(runners, settings.repeats, settings.min_time / 2)
    for entry, runner in zip(entries, runners):
        seconds = profiling.summarize(measured[runner.name]["seconds_per_unit"])
        entry["ms"] = {k: (v * 1e3 if k != "n" else v) for k, v in seconds.items()}
        entry["flops_per_s"] = entry["flops"] / seconds["median"]
    best = max(entries, key=lambda e: e["flops_per_s"])
    return {"sizes": entries, "peak_flops_per_s": best["flops_per_s"],
            "peak_rows": best["rows"], "dtype": "float32"}


# ------------------------------------------------------------------- throughput
def run_throughput(settings: Settings, data: dict, cache: dict) -> list[dict[str, Any]]:
    """Every variant at every K: compile, XLA FLOPs and memory, parameter bytes, then all
    of them timed interleaved. ``cache`` keeps the compiled ``update_n`` for reuse."""
    entries, runners = [], []
    for name, critic, batching in VARIANTS:
        for k in settings.ks:
            agent = make_agent(settings, critic, batching, k)
            state = fresh_state(agent)
            step = jax.jit(functools.partial(agent.update_n, num_steps=settings.chunk),
                           donate_argnums=0)
            lowered, compiled, lower_s, compile_s = timed_compile(step, state, data)
            cache[(name, k, settings.chunk)] = compiled
            batch = sample_batch(jax.random.PRNGKey(1), data, agent.config.batch_size)
            actor_lowered = jax.jit(agent._actor_step).lower(state, batch,
                                                             jax.random.PRNGKey(2))
            update_flops = profiling.flops_of(lowered)
            actor_flops = profiling.flops_of(actor_lowered)
            dims = profiling.layer_dims(settings.obs_dim + settings.act_dim, settings.hidden)
            param_bytes = profiling.tree_bytes(state.critic_params)
            formula = profiling.critic_param_formula(critic, dims, k)
            itemsize = jax.tree.leaves(state.critic_params)[0].dtype.itemsize
            entry = {
                "variant": name, "critic": critic, "batching": batching, "K": k,
                "batch_size": agent.config.batch_size, "chunk": settings.chunk,
                "lower_s": lower_s, "compile_s": compile_s,
                "flops_update_as_counted": update_flops, "flops_actor_step": actor_flops,
                "flops_per_update": profiling.average_update_flops(
                    update_flops, actor_flops, settings.policy_freq),
                "memory": {
                    "critic_param_count": profiling.tree_size(state.critic_params),
                    "critic_param_bytes": param_bytes,
                    "formula_param_count": formula,
                    "formula_param_bytes": formula * itemsize,
                    "matches_formula": param_bytes == formula * itemsize,
                    "train_state_bytes": profiling.tree_bytes(state),
                    "xla": profiling.memory_of(compiled),
                    "xla_of": f"update_n over {settings.chunk} updates, donated state",
                },
            }
            entries.append(entry)
            runners.append(Runner(f"{name}/K={k}", chain(compiled, state, data),
                                  settings.chunk))
            log(f"  compiled {name:10s} K={k:<3d} B={agent.config.batch_size:<4d} "
                f"lower {lower_s:5.2f}s compile {compile_s:5.2f}s")
    log(f"  timing {len(runners)} configurations x {settings.repeats} repeats ...")
    measured = measure(runners, settings.repeats, settings.min_time)
    for entry, runner in zip(entries, runners):
        m = measured[runner.name]
        entry.update(ms_per_update=timing_summary(m), updates_per_s=rate_summary(m),
                     warmup_s=m["warmup_s"], calls_per_repeat=m["calls_per_repeat"],
                     seconds_per_update=m["seconds_per_unit"])
    return entries


def add_ratios(entries: list[dict[str, Any]], peak_flops: float | None) -> None:
    """Cost against the single network (the dense net, ensemble K = 1) and against each
    variant's own K = 1; speed-up over the ensemble at the same K; efficiency."""
    by = {(e["variant"], e["K"]): e for e in entries}
    single = by.get(("ensemble", 1))
    for e in entries:
        t = e["ms_per_update"]["median"]
        own = by.get((e["variant"], 1))
        ens = by.get(("ensemble", e["K"]))
        temp = e["memory"]["xla"].get("temp_size_in_bytes")
        e["cost_vs_single"] = profiling.ratio(t, single and single["ms_per_update"]["median"])
        e["cost_vs_own_k1"] = profiling.ratio(t, own and own["ms_per_update"]["median"])
        e["speedup_vs_ensemble"] = profiling.ratio(ens and ens["ms_per_update"]["median"], t)
        e["memory"]["temp_vs_single"] = profiling.ratio(
            temp, single and single["memory"]["xla"].get("temp_size_in_bytes"))
        e["memory"]["temp_vs_ensemble"] = profiling.ratio(
            temp, ens and ens["memory"]["xla"].get("temp_size_in_bytes"))
        e["memory"]["params_vs_single"] = profiling.ratio(
            e["memory"]["critic_param_bytes"],
            single and single["memory"]["critic_param_bytes"])
        flops = e["flops_per_update"]
        e["flops_per_s"] = flops / (t / 1e3) if flops else None
        e["pct_of_matmul_peak"] = (100.0 * profiling.ratio(e["flops_per_s"], peak_flops)
                                   if e["flops_per_s"] and peak_flops else None)


# ---------------------------------------------------------------- critic forward
def run_forward(settings: Settings, data: dict) -> list[dict[str, Any]]:
    """The K-head critic forward alone, as the critic target uses it (tile / ensemble:
    every head on the B rows; split: each head on its B / K), ``reps`` chained per call."""
    reps = 10
    entries, runners = [], []
    for name, critic, batching in VARIANTS:
        for k in settings.ks:
            agent = make_agent(settings, critic, batching, k)
            params = fresh_state(agent).critic_params
            b = agent.config.batch_size
            members = ((lambda x, k=k, b=b: x.reshape((k, b // k) + x.shape[1:]))
                       if batching == "split"
                       else (lambda x, k=k: jnp.broadcast_to(x, (k,) + x.shape)))
            obs, act = data["observations"][:b], data["actions"][:b]

            def loop(carry, params, obs, act, apply=agent.critic.apply, members=members):
                def body(_, c):  # c feeds back so no product can be hoisted out
                    q = apply(params, members(obs + c), members(act))
                    return 1e-6 * jnp.mean(q)
                return jax.lax.fori_loop(0, reps, body, carry), None

            carry = jnp.zeros((), jnp.float32)
            _, compiled, _, compile_s = timed_compile(jax.jit(loop), carry, params, obs, act)
            runners.append(Runner(f"{name}/K={k}", chain(compiled, carry, params, obs, act),
                                  reps))
            entries.append({"variant": name, "K": k, "batch_size": b,
                            "compile_s": compile_s})
    measured = measure(runners, settings.repeats, settings.min_time / 2)
    single = None
    for entry, runner in zip(entries, runners):
        entry["ms_per_forward"] = timing_summary(measured[runner.name])
        if entry["variant"] == "ensemble" and entry["K"] == 1:
            single = entry["ms_per_forward"]["median"]
    for entry in entries:
        entry["cost_vs_single"] = profiling.ratio(entry["ms_per_forward"]["median"], single)
    return entries


# ---------------------------------------------------------------------- arg-min
def run_argmin(settings: Settings, data: dict) -> list[dict[str, Any]]:
    """The actor + alpha step of MIMO tile with the arg-min-only backward against the plain
    ``jnp.min`` backward, ``chunk`` steps per call on one fixed batch."""
    entries, runners = [], []
    for k in settings.argmin_ks:
        for argmin in (True, False):
            agent = make_agent(settings, "mimo", "tile", k, argmin_backward=argmin)
            state = fresh_state(agent)
            batch = sample_batch(jax.random.PRNGKey(1), data, agent.config.batch_size)
            keys = jax.random.split(jax.random.PRNGKey(2), settings.chunk)

            def steps(state, batch, keys, agent=agent):
                body = lambda s, key: (agent._actor_step(s, batch, key)[0], None)
                return jax.lax.scan(body, state, keys)

            _, compiled, _, compile_s = timed_compile(jax.jit(steps, donate_argnums=0),
                                                      state, batch, keys)
            name = f"K={k}/{'argmin' if argmin else 'plain'}"
            runners.append(Runner(name, chain(compiled, state, batch, keys), settings.chunk))
            entries.append({"K": k, "backward": "argmin" if argmin else "plain_min",
                            "compile_s": compile_s})
    measured = measure(runners, settings.repeats, settings.min_time)
    for entry, runner in zip(entries, runners):
        entry["ms_per_actor_step"] = timing_summary(measured[runner.name])
    out = []
    for k in settings.argmin_ks:
        pair = {e["backward"]: e for e in entries if e["K"] == k}
        out.append({"K": k, "argmin": pair["argmin"], "plain_min": pair["plain_min"],
                    "speedup": profiling.ratio(pair["plain_min"]["ms_per_actor_step"]["median"],
                                               pair["argmin"]["ms_per_actor_step"]["median"])})
    return out


# ------------------------------------------------------------------------- seeds
def run_seeds(settings: Settings, data: dict, cache: dict) -> dict[str, Any]:
    """S seeds vmapped in one call against S single-seed runs, one after another (each
    waited for), both ``seeds_chunk`` updates per seed per call: total updates / s."""
    agent = make_agent(settings, "mimo", "tile", settings.seeds_k)
    n = settings.seeds_chunk
    single_compiled = cache.get(("mimo-tile", settings.seeds_k, n))
    single_compile_s = None  # None: reused from the throughput section
    if single_compiled is None:
        single = jax.jit(functools.partial(agent.update_n, num_steps=n), donate_argnums=0)
        _, single_compiled, _, single_compile_s = timed_compile(single, fresh_state(agent),
                                                                data)
        cache[("mimo-tile", settings.seeds_k, n)] = single_compiled
    runners, rows = [], []
    for s in settings.seeds:
        vmapped = seeds_lib.vmapped_update_n(agent, n)
        states = seeds_lib.init_seeds(agent, seeds_lib.seed_keys(0, s))
        _, compiled, _, compile_s = timed_compile(vmapped, states, data)
        runners.append(Runner(f"vmapped/S={s}", chain(compiled, states, data), s * n))
        holders = [fresh_state(agent, seed) for seed in range(s)]

        def sequential(holders=holders):
            for i in range(len(holders)):
                holders[i] = single_compiled(holders[i], data)[0]
                jax.block_until_ready(holders[i])

        runners.append(Runner(f"sequential/S={s}", sequential, s * n))
        rows.append({"S": s, "vmapped_compile_s": compile_s})
    measured = measure(runners, settings.repeats, settings.min_time)
    for row in rows:
        v, q = measured[f"vmapped/S={row['S']}"], measured[f"sequential/S={row['S']}"]
        row["vmapped_updates_per_s"] = rate_summary(v)
        row["sequential_updates_per_s"] = rate_summary(q)
        row["speedup"] = profiling.ratio(row["vmapped_updates_per_s"]["median"],
                                         row["sequential_updates_per_s"]["median"])
    return {"variant": "mimo-tile", "K": settings.seeds_k, "updates_per_seed_per_call": n,
            "single_seed_compile_s": single_compile_s, "rows": rows}


# ---------------------------------------------------------------------- dispatch
def run_dispatch(settings: Settings, data: dict, cache: dict) -> dict[str, Any]:
    """One ``update_n`` call of D updates against D Python-level calls of a jitted
    sample-then-update (the same work as one scan step), waited for at the end."""
    k, d = settings.dispatch_k, settings.dispatch_steps
    agent = make_agent(settings, "mimo", "tile", k)
    compiled_scan = cache.get(("mimo-tile", k, d))
    scan_compile_s = None
    if compiled_scan is None:
        scan = jax.jit(functools.partial(agent.update_n, num_steps=d), donate_argnums=0)
        _, compiled_scan, _, scan_compile_s = timed_compile(scan, fresh_state(agent), data)

    def sample_and_update(state, data):
        key, sample_key = jax.random.split(state.key)
        batch = sample_batch(sample_key, data, agent.config.batch_size)
        return agent.update(state.replace(key=key), batch)

    _, compiled_step, _, step_compile_s = timed_compile(
        jax.jit(sample_and_update, donate_argnums=0), fresh_state(agent), data)
    holder = [fresh_state(agent, 1)]

    def python_loop():
        state = holder[0]
        for _ in range(d):
            state = compiled_step(state, data)[0]
        holder[0] = jax.block_until_ready(state)

    runners = [Runner("update_n", chain(compiled_scan, fresh_state(agent), data), d),
               Runner("python_loop", python_loop, d)]
    measured = measure(runners, max(1, min(settings.repeats, 3)), 0.0)
    scan_rate, loop_rate = rate_summary(measured["update_n"]), rate_summary(
        measured["python_loop"])
    overhead_us = (1e6 / loop_rate["median"] - 1e6 / scan_rate["median"])
    return {"variant": "mimo-tile", "K": k, "steps": d, "scan_compile_s": scan_compile_s,
            "step_compile_s": step_compile_s, "update_n_updates_per_s": scan_rate,
            "python_loop_updates_per_s": loop_rate,
            "speedup": profiling.ratio(scan_rate["median"], loop_rate["median"]),
            "overhead_us_per_python_call": overhead_us}


# ------------------------------------------------------------------------ targets
def evaluate_targets(results: dict[str, Any]) -> list[dict[str, Any]]:
    """The issue's targets for this CPU, each PASS / MISS, or SKIP where not measured."""
    out = []

    def add(name, description, value, threshold, passed):
        status = "SKIP" if passed is None else ("PASS" if passed else "MISS")
        out.append({"name": name, "description": description, "value": value,
                    "threshold": threshold, "status": status})

    entries = results.get("throughput") or []
    by = {(e["variant"], e["K"]): e for e in entries}
    ms = lambda v, k: by[(v, k)]["ms_per_update"]["median"] if (v, k) in by else None

    t = ms("mimo-split", 10)
    add("split_k10_ms", "full MIMO update, split, K = 10: at most 8 ms", t,
        TARGET_SPLIT_K10_MS, None if t is None else t <= TARGET_SPLIT_K10_MS)
    t = ms("mimo-tile", 10)
    add("tile_k10_ms", "full MIMO update, tile, K = 10: at most 28 ms", t,
        TARGET_TILE_K10_MS, None if t is None else t <= TARGET_TILE_K10_MS)
    pairs = [(k, ms("mimo-tile", k), ms("ensemble", k)) for k in sorted({e["K"] for e in entries})]
    pairs = [(k, a, b) for k, a, b in pairs if a is not None and b is not None]
    slower = [k for k, a, b in pairs if a > b]
    add("tile_not_slower_than_ensemble", "MIMO tile no slower than the ensemble at any K",
        {"slower_at_K": slower, "tile_over_ensemble": {k: a / b for k, a, b in pairs}}, 1.0,
        None if not pairs else not slower)

    tile = sorted((e for e in entries if e["variant"] == "mimo-tile" and e["flops_per_s"]),
                  key=lambda e: e["K"])
    base = next((e["flops_per_s"] for e in tile if e["K"] == 1), None)
    below = [e["K"] for e in tile if base is not None and e["flops_per_s"] < base]
    add("flops_not_below_k1", "MIMO tile: achieved FLOP/s at every K at least that at K = 1",
        {"below_at_K": below, "flops_per_s": {e["K"]: e["flops_per_s"] for e in tile}},
        base, None if base is None or len(tile) < 2 else not below)
    pct = by.get(("mimo-tile", 10), {}).get("pct_of_matmul_peak")
    add("pct_of_peak_k10", "MIMO tile, K = 10: at least 60 % of the measured matmul peak",
        pct, TARGET_PCT_OF_PEAK_K10, None if pct is None else pct >= TARGET_PCT_OF_PEAK_K10)

    argmin = {row["K"]: row for row in results.get("argmin") or []}
    speed = argmin.get(10, {}).get("speedup")
    add("argmin_speedup_k10", "actor step, arg-min backward, K = 10: at least 2x faster "
        "than the plain jnp.min backward", speed, TARGET_ARGMIN_SPEEDUP_K10,
        None if speed is None else speed >= TARGET_ARGMIN_SPEEDUP_K10)

    seed_rows = {row["S"]: row for row in (results.get("seeds") or {}).get("rows", [])}
    speed = seed_rows.get(8, {}).get("speedup")
    add("seeds8_vmapped", "8 vmapped seeds: at least as many updates/s as 8 sequential runs",
        speed, 1.0, None if speed is None else speed >= 1.0)

    matches = {f"{e['variant']}/K={e['K']}": e["memory"]["matches_formula"] for e in entries}
    add("param_bytes_formula", "parameter bytes exactly as the formulas say", matches, None,
        None if not matches else all(matches.values()))
    for variant in ("mimo-tile", "mimo-split"):
        frac = by.get((variant, 50), {}).get("memory", {}).get("temp_vs_ensemble")
        add(f"temp_bytes_k50_{variant}", f"{variant}, K = 50: compiled update's temporary "
            "bytes at most half of the naive ensemble's", frac,
            TARGET_TEMP_BYTES_FRACTION_K50,
            None if frac is None else frac <= TARGET_TEMP_BYTES_FRACTION_K50)
    return out


# -------------------------------------------------------------------------- output
def _fmt(value, spec=".2f", missing="-"):
    return missing if value is None else format(value, spec)


def _mmm(summary, spec=".2f"):
    return f"{summary['median']:{spec}} [{summary['min']:{spec}}, {summary['max']:{spec}}]"


def _mib(n):
    return None if n is None else n / 2**20


def format_report(results: dict[str, Any]) -> str:
    """The printed tables: one per section, then the targets."""
    lines = []
    p, s = results["platform"], results["settings"]
    lines += [f"platform: {p['backend']} / {p['device_kind']} x{p['device_count']}, "
              f"{p['threads_available']} threads ({p['cpu_model']}), jax {p['versions']['jax']}"
              f", jaxlib {p['versions']['jaxlib']}, flax {p['versions']['flax']}; load "
              f"{_fmt((p.get('load_average_start') or [None])[0])} -> "
              f"{_fmt((results.get('load_average_end') or [None])[0])}",
              f"shapes: batch {s['batch_size']}, nets {'x'.join(map(str, s['hidden']))}, "
              f"obs {s['obs_dim']} / act {s['act_dim']}; median [min, max] of "
              f"{s['repeats']} repeats; warm-up excluded"]
    entries = results.get("throughput")
    if entries:
        refs = REFERENCE_ELSEWHERE["ms_per_update"]
        lines += ["", "== full update (ms/update; x single = cost against the dense single "
                  "network, ensemble K=1; speed-up = ensemble / MIMO at the same K)"]
        lines.append(f"{'variant':10s} {'K':>3s} {'B':>4s} {'ms/update':>24s} {'upd/s':>7s} "
                     f"{'x single':>8s} {'speed-up':>8s} {'GFLOP/s':>8s} {'% peak':>6s} "
                     f"{'compile s':>9s}")
        for e in entries:
            lines.append(
                f"{e['variant']:10s} {e['K']:>3d} {e['batch_size']:>4d} "
                f"{_mmm(e['ms_per_update']):>24s} {e['updates_per_s']['median']:>7.1f} "
                f"{_fmt(e['cost_vs_single']):>8s} {_fmt(e['speedup_vs_ensemble']):>8s} "
                f"{_fmt(e['flops_per_s'] and e['flops_per_s'] / 1e9, '.1f'):>8s} "
                f"{_fmt(e['pct_of_matmul_peak'], '.1f'):>6s} {e['compile_s']:>9.2f}")
        lines += ["", "   reference, " + REFERENCE_ELSEWHERE["note"] + ":"]
        ks = sorted({e["K"] for e in entries} | {k for r in refs.values() for k in r})
        lines.append(f"   {'K':>3s} " + " ".join(f"{n:>12s}" for n in
                                                 ["MIMO tile", "MIMO split", "ensemble",
                                                  *refs]))
        by = {(e["variant"], e["K"]): e["ms_per_update"]["median"] for e in entries}
        for k in ks:
            ours = [_fmt(by.get((v, k)), ".1f") for v in ("mimo-tile", "mimo-split", "ensemble")]
            theirs = [_fmt(r.get(k), ".0f") + "*" if k in r else "-" for r in refs.values()]
            lines.append(f"   {k:>3d} " + " ".join(f"{x:>12s}" for x in ours + theirs))
        lines.append("   (* = measured elsewhere, not by this run)")
        peak = results.get("matmul_peak")
        if peak:
            lines += ["", f"== matmul peak: {peak['peak_flops_per_s'] / 1e9:.1f} GFLOP/s "
                      f"(best of jnp.dot (M, H) @ (H, H), M = "
                      f"{', '.join(str(z['rows']) for z in peak['sizes'])}; best at M = "
                      f"{peak['peak_rows']})"]
        lines += ["", "== memory (critic parameter bytes; XLA memory analysis of the compiled "
                  "update_n, MiB: temp = its temporaries; peak includes its arguments, the "
                  f"train state and the {_mib(results.get('dataset_bytes')) or 0:.1f} MiB "
                  "on-device dataset)"]
        lines.append(f"{'variant':10s} {'K':>3s} {'param B':>10s} {'formula':>10s} {'ok':>3s} "
                     f"{'x single':>8s} {'temp MiB':>9s} {'peak MiB':>9s} {'temp x1':>8s} "
                     f"{'temp/ens':>8s}")
        for e in entries:
            m = e["memory"]
            lines.append(
                f"{e['variant']:10s} {e['K']:>3d} {m['critic_param_bytes']:>10d} "
                f"{m['formula_param_bytes']:>10d} {'yes' if m['matches_formula'] else 'NO':>3s} "
                f"{_fmt(m['params_vs_single']):>8s} "
                f"{_fmt(_mib(m['xla'].get('temp_size_in_bytes'))):>9s} "
                f"{_fmt(_mib(m['xla'].get('peak_memory_in_bytes'))):>9s} "
                f"{_fmt(m['temp_vs_single']):>8s} {_fmt(m['temp_vs_ensemble']):>8s}")
    forward = results.get("forward")
    if forward:
        lines += ["", "== critic forward, K heads (ms; x single = against the dense net, K=1)"]
        for e in forward:
            shown = _mmm(e["ms_per_forward"], ".3f")
            lines.append(f"{e['variant']:10s} K={e['K']:<3d} {shown:>28s}"
                         f"  x single {_fmt(e['cost_vs_single'])}")
    argmin = results.get("argmin")
    if argmin:
        lines += ["", "== actor + alpha step, MIMO tile (ms/step)"]
        for row in argmin:
            lines.append(f"K={row['K']:<3d} arg-min backward "
                         f"{_mmm(row['argmin']['ms_per_actor_step'])}"
                         f"   plain jnp.min {_mmm(row['plain_min']['ms_per_actor_step'])}"
                         f"   speed-up {_fmt(row['speedup'])}x")
    seeds = results.get("seeds")
    if seeds:
        lines += ["", f"== seeds, MIMO tile K={seeds['K']} (total updates/s; "
                  f"{seeds['updates_per_seed_per_call']} updates per seed per call)"]
        for row in seeds["rows"]:
            vmapped = _mmm(row["vmapped_updates_per_s"], ".1f")
            sequential = _mmm(row["sequential_updates_per_s"], ".1f")
            lines.append(f"S={row['S']:<2d} vmapped {vmapped:>24s}   sequential {sequential:>24s}"
                         f"   speed-up {_fmt(row['speedup'])}x")
    d = results.get("dispatch")
    if d:
        lines += ["", f"== dispatch, MIMO tile K={d['K']}: {d['steps']} updates (updates/s)",
                  f"update_n (one call) {_mmm(d['update_n_updates_per_s'], '.1f')}   "
                  f"{d['steps']} Python calls {_mmm(d['python_loop_updates_per_s'], '.1f')}   "
                  f"speed-up {_fmt(d['speedup'])}x   overhead "
                  f"{_fmt(d['overhead_us_per_python_call'], '.0f')} us/call"]
    lines += ["", "== targets for this CPU (issue #4)"]
    for t in results.get("targets", []):
        value = t["value"]
        shown = _fmt(value, ".3g") if isinstance(value, (int, float)) or value is None else ""
        lines.append(f"[{t['status']:4s}] {t['description']}" + (f": {shown}" if shown else ""))
        if isinstance(value, dict) and t["status"] == "MISS":
            lines.append(f"        {json.dumps(value, default=str)[:200]}")
    lines.append(f"\nelapsed {results['elapsed_s']:.0f} s")
    return "\n".join(lines)


def write_plot(results: dict[str, Any], path: str) -> None:
    """Cost against K relative to the single network: update time, critic forward time,
    memory, and absolute ms/update beside the figures measured elsewhere."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from matplotlib import ticker

    def log_axes(ax, xticks):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xticks(xticks, [str(k) for k in xticks])
        ax.xaxis.set_minor_locator(ticker.NullLocator())
        ax.yaxis.set_major_locator(ticker.LogLocator(subs=(1.0, 2.0, 5.0)))
        ax.yaxis.set_major_formatter(ticker.FuncFormatter(lambda v, _: f"{v:g}"))
        ax.yaxis.set_minor_locator(ticker.NullLocator())
        ax.set_xlabel("ensemble size K")
        ax.grid(alpha=0.3)

    styles = {"mimo-tile": ("C0", "o", "MIMO tile"), "mimo-split": ("C2", "s", "MIMO split"),
              "ensemble": ("C3", "^", "naive ensemble")}
    entries = results.get("throughput") or []
    forward = results.get("forward") or []
    fig, axes = plt.subplots(2, 2, figsize=(11, 8.5))
    p = results["platform"]
    fig.suptitle(f"MIMO-Q cost against K, relative to one dense network (K = 1)\n"
                 f"{p['backend']} / {p['device_kind']}, {p['threads_available']} threads, "
                 f"batch {results['settings']['batch_size']}, "
                 f"{'x'.join(map(str, results['settings']['hidden']))} nets", fontsize=11)
    ks = sorted({e["K"] for e in entries} | {e["K"] for e in forward})

    def panel(ax, rows, value, title, ylabel, linear=True):
        for variant, (color, marker, label) in styles.items():
            pts = sorted((e["K"], value(e)) for e in rows if e["variant"] == variant
                         and value(e) is not None)
            if pts:
                ax.plot(*zip(*pts), color=color, marker=marker, label=label)
        if linear and ks:
            ax.plot(ks, ks, color="grey", ls=":", lw=1, label="linear in K")
        ax.axhline(1.0, color="black", lw=0.6)
        log_axes(ax, ks)
        ax.set_title(title, fontsize=10)
        ax.set_ylabel(ylabel)
        ax.legend(fontsize=8)

    panel(axes[0, 0], entries, lambda e: e["cost_vs_single"],
          "full update time (critic + lazy actor + target)", "time / single network")
    panel(axes[0, 1], forward, lambda e: e["cost_vs_single"],
          "critic forward time, K heads (the paper's figure)", "time / single network")
    panel(axes[1, 0], entries, lambda e: e["memory"]["temp_vs_single"],
          "memory: XLA temporary bytes of the update (solid), critic params (dashed)",
          "bytes / single network")
    for variant, (color, marker, _) in styles.items():
        pts = sorted((e["K"], e["memory"]["params_vs_single"]) for e in entries
                     if e["variant"] == variant and e["memory"]["params_vs_single"])
        if pts and variant != "mimo-split":  # split has the same parameters as tile
            axes[1, 0].plot(*zip(*pts), color=color, marker=marker, ls="--", mfc="none")
    axes[1, 0].plot([], [], color="black", ls="--", marker="o", mfc="none",
                    label="critic parameters (tile = split)")
    axes[1, 0].legend(fontsize=8)
    ax = axes[1, 1]
    for variant, (color, marker, label) in styles.items():
        rows = sorted((e for e in entries if e["variant"] == variant), key=lambda e: e["K"])
        if rows:
            k = [e["K"] for e in rows]
            med = np.array([e["ms_per_update"]["median"] for e in rows])
            lo = med - np.array([e["ms_per_update"]["min"] for e in rows])
            hi = np.array([e["ms_per_update"]["max"] for e in rows]) - med
            ax.errorbar(k, med, yerr=[lo, hi], color=color, marker=marker, label=label,
                        capsize=3)
    for (name, refs), marker in zip(REFERENCE_ELSEWHERE["ms_per_update"].items(),
                                    ("x", "+", "D")):
        pts = sorted(refs.items())
        ax.plot(*zip(*pts), color="grey", marker=marker, ls="--", lw=0.8,
                label=f"{name} (measured elsewhere)")
    log_axes(ax, sorted(set(ks) | {k for r in REFERENCE_ELSEWHERE["ms_per_update"].values()
                                   for k in r}))
    ax.set_title("ms per update (median, min-max bars); grey = measured elsewhere",
                 fontsize=10)
    ax.set_ylabel("ms / update")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


# ---------------------------------------------------------------------------- main
def run(settings: Settings) -> dict[str, Any]:
    """Every requested section; returns the results dict (what the JSON holds)."""
    start = time.perf_counter()
    results: dict[str, Any] = {"platform": platform_info(),
                               "settings": dataclasses.asdict(settings),
                               "reference_elsewhere": REFERENCE_ELSEWHERE}
    p = results["platform"]
    log(f"backend {p['backend']} ({p['device_kind']}), jax {p['versions']['jax']}, "
        f"{p['threads_available']} threads; settings {results['settings']}")
    data = synthetic_data(settings)
    results["dataset_bytes"] = profiling.tree_bytes(data)
    cache: dict = {}  # compiled update_n by (variant, K, steps), shared by the sections
    elapsed = results["section_elapsed_s"] = {}
    section_start = time.perf_counter()

    def done(section):
        nonlocal section_start
        elapsed[section] = time.perf_counter() - section_start
        section_start = time.perf_counter()
        log(f"  ({section}: {elapsed[section]:.0f} s)")

    if "throughput" in settings.sections:
        log("[throughput] full update, every variant at every K")
        entries = run_throughput(settings, data, cache)
        rows = {settings.batch_size * k for k in settings.ks} | {settings.batch_size}
        log("[throughput] matmul peak")
        results["matmul_peak"] = matmul_peak(settings, sorted(rows))
        add_ratios(entries, results["matmul_peak"]["peak_flops_per_s"])
        results["throughput"] = entries
        done("throughput")
    if "forward" in settings.sections:
        log("[forward] critic forward")
        results["forward"] = run_forward(settings, data)
        done("forward")
    if "argmin" in settings.sections:
        log("[argmin] actor step, arg-min against plain min backward")
        results["argmin"] = run_argmin(settings, data)
        done("argmin")
    if "seeds" in settings.sections:
        log("[seeds] vmapped against sequential")
        results["seeds"] = run_seeds(settings, data, cache)
        done("seeds")
    if "dispatch" in settings.sections:
        log("[dispatch] update_n against a Python loop")
        results["dispatch"] = run_dispatch(settings, data, cache)
        done("dispatch")
    results["targets"] = evaluate_targets(results)
    results["load_average_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    results["elapsed_s"] = time.perf_counter() - start
    return results


def main(argv: Sequence[str]) -> None:
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments {argv[1:]}")
    settings = settings_from_flags()
    results = run(settings)
    print()
    print(format_report(results), flush=True)
    if FLAGS.json:
        with open(FLAGS.json, "w") as f:
            json.dump(_jsonable(results), f, indent=1)
        log(f"wrote {FLAGS.json}")
    if FLAGS.plot:
        write_plot(results, FLAGS.plot)
        log(f"wrote {FLAGS.plot}")


if __name__ == "__main__":
    app.run(main)
