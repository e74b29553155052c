"""The algorithms of the harness, as plug-ins with MIMO-Q's agent shape.

    agent = make_agent(config, obs_dim, act_dim, data)   # by config.algo
    state = seeds.init_seeds(agent, keys, eta=np.array([...]))  # sweepable() names

Every agent has ``init(key, **hparams)``, pure ``update(state, batch)``, ``update_n``,
``act``, ``diagnostics``, a state whose ``step`` is the shared int32 scalar and whose
``hparams`` leaf holds the algorithm's sweepable scalars, and the dataset's transforms
(``mimoq_jax.data.transforms``, per ``Config.normalize_states`` / ``normalize_rewards``).
SAC-N, EDAC, CQL and PBRL are ``mimoq_jax.agent.MIMOQ`` subclasses (MIMO-Q's metric keys
plus their own); BC, TD3-BC and IQL are standalone classes composed of
``mimoq_jax.algorithms.common`` (their own metric keys: BC reports no critic metrics).
"""

from __future__ import annotations

from typing import Mapping, Union

import numpy as np

from mimoq_jax.algorithms.base import BASE_SWEEPABLE, MIMOQAgent, PluginAgent
from mimoq_jax.algorithms.bc import BC
from mimoq_jax.algorithms.cql import CQL
from mimoq_jax.algorithms.edac import EDAC
from mimoq_jax.algorithms.iql import IQL
from mimoq_jax.algorithms.pbrl import PBRL
from mimoq_jax.algorithms.td3_bc import TD3BC
from mimoq_jax.config import ALGORITHMS, Config
from mimoq_jax.data.transforms import data_stats

Agent = Union[PluginAgent, BC, TD3BC, IQL]

# One agent class per algorithm name; the names themselves are config.ALGORITHMS.
AGENTS: dict[str, type[Agent]] = {
    "mimoq": MIMOQAgent,  # rank-one MIMO critic
    "sac_n": MIMOQAgent,  # the same agent with a naive ensemble (config.critic == "ensemble")
    "edac": EDAC,
    "cql": CQL,
    "pbrl": PBRL,
    "bc": BC,
    "td3_bc": TD3BC,
    "iql": IQL,
}
assert set(AGENTS) == set(ALGORITHMS), "every Config.algo needs an agent class"


def agent_class(algo: str) -> type[Agent]:
    """The agent class of ``algo`` (one of ``ALGORITHMS``)."""
    if algo not in AGENTS:
        raise ValueError(f"unknown algo {algo!r}; known: {', '.join(ALGORITHMS)}")
    return AGENTS[algo]


def make_agent(config: Config, obs_dim: int, act_dim: int,
               data: Mapping[str, np.ndarray] | None = None) -> Agent:
    """The agent ``config.algo`` names, for observations ``(obs_dim,)`` and actions
    ``(act_dim,)``, owning the transforms its config switches on (``data_stats`` of
    ``data``, the transition dict it will train on: needed when one is on)."""
    stats = data_stats(data, config.normalize_states, config.normalize_rewards)
    return agent_class(config.algo)(config, obs_dim, act_dim, stats)


def sweepable(algo: str) -> tuple[str, ...]:
    """The scalars of ``algo`` a vmapped sweep may vary (keywords of its ``init``)."""
    return agent_class(algo).sweepable()


__all__ = ["ALGORITHMS", "AGENTS", "Agent", "BASE_SWEEPABLE", "BC", "CQL", "EDAC", "IQL",
           "MIMOQAgent", "PBRL", "PluginAgent", "TD3BC", "agent_class", "make_agent",
           "sweepable"]
