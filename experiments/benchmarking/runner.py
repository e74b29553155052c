"""One benchmark run: every requested section, in order, into one results dict."""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import jax
import numpy as np

from experiments.benchmarking import profiling, sections
from experiments.benchmarking.end_to_end import TrainLoop, run_end_to_end
from experiments.benchmarking.fixtures import synthetic_data
from experiments.benchmarking.seed_candidates import run_seeds
from experiments.benchmarking.settings import Settings
from experiments.benchmarking.table3 import run_algorithms
from experiments.benchmarking.targets import evaluate_targets
from experiments.benchmarking.timing import (load_average, log, platform_info,
                                             shared_compilation_cache)


def run(settings: Settings, train_loop: TrainLoop | None = None) -> dict[str, Any]:
    """Every section of ``settings.sections``; ``train_loop`` runs the end-to-end row (the
    section is skipped without one). Returns what the JSON holds."""
    start = time.perf_counter()
    results: dict[str, Any] = {"platform": platform_info(),
                               "settings": dataclasses.asdict(settings)}
    p = results["platform"]
    log(f"backend {p['backend']} ({p['device_kind']} x{p['device_count']}), jax "
        f"{p['versions']['jax']}, {p['threads_available']} threads, load "
        f"{p['load_average_start']}")
    elapsed = results["section_elapsed_s"] = {}
    with shared_compilation_cache():
        data = synthetic_data(settings.dataset_size, settings.obs_dim, settings.act_dim)
        results["dataset_bytes"] = profiling.tree_bytes(data)
        for section in settings.sections:
            t0 = time.perf_counter()
            log(f"[{section}] (load {load_average()})")
            if section == "throughput":
                results["throughput"] = sections.run_throughput(settings, data)
                rows = {settings.batch_size * k for k in settings.ks}
                results["matmul_peak"] = sections.matmul_peak(settings, sorted(rows))
                sections.add_ratios(results["throughput"],
                                    results["matmul_peak"]["peak_flops_per_s"])
            elif section == "end_to_end":
                if train_loop is None:
                    log("  skipped: no training loop given")
                    continue
                host = {k: np.asarray(v) for k, v in jax.device_get(data).items()}
                results["end_to_end"] = run_end_to_end(settings, host, train_loop,
                                                       results.get("throughput"))
            elif section == "forward":
                results["forward"] = sections.run_forward(settings, data)
            elif section == "argmin":
                results["argmin"] = sections.run_argmin(settings, data)
            elif section == "seeds":
                agent = sections.variant_agent(settings, "mimo", "tile", settings.seeds_k)
                results["seeds"] = run_seeds(settings, agent, data)
            elif section == "dispatch":
                results["dispatch"] = sections.run_dispatch(settings, data)
            elif section == "algorithms":
                results["algorithms"] = run_algorithms(settings)
            elapsed[section] = time.perf_counter() - t0
            log(f"  ({section}: {elapsed[section]:.0f} s, load {load_average()})")
    results["targets"] = evaluate_targets(results)
    results["load_average_end"] = load_average()
    results["elapsed_s"] = time.perf_counter() - start
    return results
