"""Clocks: interleaved repeats, compile timing, and what a figure depends on (platform)."""

from __future__ import annotations

import contextlib
import importlib.metadata
import math
import os
import platform
import sys
import tempfile
import time
from typing import Any, Callable, Iterator, Sequence

import jax

from experiments.benchmarking import profiling


def log(message: str) -> None:
    print(message, flush=True)


def load_average() -> list[float] | None:
    return list(os.getloadavg()) if hasattr(os, "getloadavg") else None


class Runner:
    """Something to time: ``call()`` does ``units`` units of work and blocks until done."""

    def __init__(self, name: str, call: Callable[[], None], units: int):
        self.name, self.call, self.units = name, call, units


def chain(step: Callable, state: Any, *args: Any) -> Callable[[], None]:
    """``call()`` that runs ``state = step(state, *args)[0]`` and waits for it."""
    holder = [state]

    def call():
        holder[0] = step(holder[0], *args)[0]
        jax.block_until_ready(holder[0])

    return call


def measure(runners: Sequence[Runner], repeats: int, min_time: float
            ) -> dict[str, dict[str, Any]]:
    """Seconds per unit of each runner: two warm-up calls each (excluded), then ``repeats``
    rounds in which each runner in turn makes enough calls to last ``min_time`` -- so a
    load change on a shared machine hits every runner alike."""
    warm, calls = {}, {}
    for r in runners:
        t0 = time.perf_counter()
        r.call()  # compiles (or loads) what it runs
        warm[r.name] = time.perf_counter() - t0
        t0 = time.perf_counter()
        r.call()  # a warm call sizes the repeats
        calls[r.name] = max(1, math.ceil(min_time / max(time.perf_counter() - t0, 1e-9)))
    per_unit: dict[str, list[float]] = {r.name: [] for r in runners}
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


def ms_summary(measured: dict[str, Any]) -> dict[str, float]:
    """``median / min / max`` of milliseconds per unit."""
    return profiling.summarize([t * 1e3 for t in measured["seconds_per_unit"]])


def rate_summary(measured: dict[str, Any]) -> dict[str, float]:
    """Units per second: median / min / max of ``1 / (seconds per unit)``."""
    return profiling.summarize([1.0 / t for t in measured["seconds_per_unit"]])


def timed_compile(fn: Callable, *args) -> tuple[Any, Any, float, float]:
    """``(lowered, compiled, lower_s, compile_s)`` of a jitted ``fn`` for these arguments."""
    t0 = time.perf_counter()
    lowered = fn.lower(*args)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    return lowered, compiled, t1 - t0, time.perf_counter() - t1


@contextlib.contextmanager
def shared_compilation_cache() -> Iterator[str | None]:
    """A private on-disk compilation cache for the run: the executable compiled for XLA's
    cost and memory analysis is then loaded, not compiled again, by the training path's own
    first call (and by the training loop's). A cache the user configured is left alone."""
    if jax.config.jax_compilation_cache_dir:
        yield jax.config.jax_compilation_cache_dir
        return
    old = (jax.config.jax_persistent_cache_min_compile_time_secs,
           jax.config.jax_persistent_cache_min_entry_size_bytes)
    with tempfile.TemporaryDirectory(prefix="mimoq-bench-xla-") as path:
        jax.config.update("jax_compilation_cache_dir", path)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
        try:
            yield path
        finally:
            jax.config.update("jax_compilation_cache_dir", None)
            jax.config.update("jax_persistent_cache_min_compile_time_secs", old[0])
            jax.config.update("jax_persistent_cache_min_entry_size_bytes", old[1])


def platform_info() -> dict[str, Any]:
    """Backend, devices, versions and threads: what a figure from this run depends on."""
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
            cpu_model = next((line.split(":", 1)[1].strip() for line in f
                              if line.startswith("model name")), cpu_model)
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
            "load_average_start": load_average()}
