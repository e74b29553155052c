"""The paper's Table 3 on this machine: ms per gradient step and XLA's peak memory of each
algorithm at its published settings, measured interleaved, as ratios to MIMO-Q."""

from __future__ import annotations

from typing import Any

from experiments.benchmarking import profiling
from experiments.benchmarking.fixtures import (TrainPath, build_agent, synthetic_data,
                                               with_episodes)
from experiments.benchmarking.settings import Settings
from experiments.benchmarking.timing import log, measure, ms_summary
from mimoq_jax.config import ALGORITHMS, PAPER_PRESET, Config, preset_for
from mimoq_jax.data.replay import agent_batch_keys

# Observation / action sizes of the two environments Table 3 is redrawn for.
SHAPES = {"halfcheetah": (17, 6), "hopper": (11, 3)}
# The paper's Table 3 (hopper-medium, one V100): seconds per epoch of 1000 gradient
# steps and memory in GB.
PAPER = {"mimoq": {"s_per_epoch": 17.8, "gb": 0.97},
         "cql": {"s_per_epoch": 32.4, "gb": 1.4},
         "pbrl": {"s_per_epoch": 103.0, "gb": 1.8}}
PAPER_DATASET = "medium"


def available_algorithms() -> tuple[str, ...]:
    """Every algorithm the registry knows, MIMO-Q first."""
    return tuple(sorted(ALGORITHMS, key=lambda a: (a != "mimoq", a)))


def paper_config(algo: str, env: str, settings: Settings) -> Config:
    """``algo`` at its published settings on ``<env>-medium`` (the ``paper`` presets), at
    the benchmark's batch size and network widths. MIMO-Q too: the paper's Table 3 times
    its own method, and the default's LayerNorm would change the base every ratio is over
    (what the LayerNorm costs is the ``--critic_layer_norm`` benchmark's)."""
    preset = preset_for(algo, PAPER_DATASET, env, preset=PAPER_PRESET)
    # The benchmark's sizes win over a preset's own (TD3-BC's and IQL's 2 x 256, batch 256).
    return Config(algo=algo, **{**preset, "batch_size": settings.batch_size,
                                "hidden_dims": settings.hidden,
                                "actor_hidden_dims": settings.hidden})


def paper_ratios() -> dict[str, dict[str, float]]:
    """The paper's time and memory of each algorithm over MIMO-Q's."""
    base = PAPER["mimoq"]
    return {algo: {"time": v["s_per_epoch"] / base["s_per_epoch"], "memory": v["gb"] / base["gb"]}
            for algo, v in PAPER.items()}


def run_algorithms(settings: Settings) -> dict[str, Any]:
    """Each algorithm x environment through the training path (one seed), compiled for its
    memory analysis, then all timed interleaved."""
    algos = settings.algorithms or available_algorithms()
    entries, runners = [], []
    for env, (obs_dim, act_dim) in SHAPES.items():
        data = synthetic_data(settings.dataset_size, obs_dim, act_dim)
        episodes = with_episodes(data)  # the statistics of TD3-BC's / IQL's transforms
        placed: dict[tuple[str, ...], Any] = {}  # one copy per batch-key set (ReBRAC's own)
        for algo in algos:
            config = paper_config(algo, env, settings)
            agent = build_agent(config, obs_dim, act_dim, episodes)
            keys = agent_batch_keys(agent)
            path = TrainPath(agent, data, placed=placed.get(keys))
            placed[keys] = path.placed
            _, compiled, _, compile_s = path.analyse(settings.algorithm_steps)
            memory = profiling.memory_of(compiled)
            entries.append({"algo": algo, "env": env, "obs_dim": obs_dim, "act_dim": act_dim,
                            "num_members": config.num_members,
                            "policy_freq": config.policy_freq, "compile_s": compile_s,
                            "peak_bytes": memory.get("peak_memory_in_bytes"),
                            "temp_bytes": memory.get("temp_size_in_bytes"),
                            "xla_memory": memory})
            runners.append(path.runner_of(f"{env}/{algo}", settings.algorithm_steps))
            log(f"  compiled {algo:6s} on {env} shapes (N={config.num_members}) in "
                f"{compile_s:.1f} s")
    measured = measure(runners, settings.repeats, settings.min_time)
    for entry, runner in zip(entries, runners):
        entry["ms_per_step"] = ms_summary(measured[runner.name])
    for entry in entries:
        base = next((e for e in entries if e["env"] == entry["env"] and e["algo"] == "mimoq"),
                    None)
        entry["time_vs_mimoq"] = profiling.ratio(entry["ms_per_step"]["median"],
                                                 base and base["ms_per_step"]["median"])
        entry["memory_vs_mimoq"] = profiling.ratio(entry["peak_bytes"],
                                                   base and base["peak_bytes"])
    return {"dataset_kind": PAPER_DATASET, "steps_per_call": settings.algorithm_steps,
            "entries": entries, "paper": PAPER, "paper_ratios": paper_ratios()}
