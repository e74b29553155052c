"""The training loop itself, evaluation off: the updates per second a user sees, beside
the throughput section's figure for the same configuration."""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from experiments.benchmarking import profiling
from experiments.benchmarking.fixtures import variant_config
from experiments.benchmarking.settings import Settings
from experiments.benchmarking.timing import log
from mimoq_jax.config import Config

# (config, host data, run folder, steps, steps per chunk) -> updates/s of each chunk the
# loop reported. Trains one seed with evaluation and checkpoints off.
TrainLoop = Callable[[Config, dict, Path, int, int], Sequence[float]]


def overall_rate(rates: Sequence[float], chunk: int) -> float | None:
    """Updates/s over the whole run: its updates over the summed chunk times."""
    if not rates:
        return None
    return len(rates) * chunk / sum(chunk / r for r in rates)


def run_end_to_end(settings: Settings, data: dict[str, np.ndarray], train_loop: TrainLoop,
                   throughput: list[dict[str, Any]] | None) -> list[dict[str, Any]]:
    """Every variant at each ``end_to_end_ks`` K through ``train_loop``, one seed,
    ``end_to_end_chunks`` chunks of ``end_to_end_chunk`` updates after the one that
    compiles; the loop's own upd/s."""
    bench = {(e["variant"], e["K"]): e for e in throughput or []}
    chunk = settings.end_to_end_chunk
    steps = (settings.end_to_end_chunks + 1) * chunk
    entries = []
    for name, critic, batching in settings.variant_rows():
        for k in settings.end_to_end_ks:
            config = variant_config(settings, critic, batching, k)
            with tempfile.TemporaryDirectory(prefix="mimoq-bench-run-") as folder:
                rates = [float(r) for r in train_loop(config, data, Path(folder), steps,
                                                      chunk)]
            rate = overall_rate(rates, chunk)
            ms = None if rate is None else 1e3 / rate
            ref = bench.get((name, k))
            ref_ms = ref and ref["ms_per_update"]["median"]
            entries.append({"variant": name, "K": k, "batch_size": config.batch_size,
                            "steps": steps, "chunk": chunk,
                            "chunk_updates_per_s": rates, "updates_per_s": rate,
                            "ms_per_update": ms, "throughput_ms_per_update": ref_ms,
                            "loop_over_throughput": profiling.ratio(ms, ref_ms)})
            log(f"  {name:10s} K={k:<3d} training loop {ms or float('nan'):6.2f} ms/update "
                f"over {len(rates)} chunks" + (f" (bench {ref_ms:.2f})" if ref_ms else ""))
    return entries
