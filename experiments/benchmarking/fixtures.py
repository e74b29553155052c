"""What the comparisons run on: synthetic device data, agents, seeded states, and the
training loop's own update path wrapped as something to time."""

from __future__ import annotations

import functools
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from experiments.benchmarking import profiling
from experiments.benchmarking.settings import Settings
from experiments.benchmarking.timing import Runner, timed_compile
from mimoq_jax import seeds as seeds_lib
from mimoq_jax.algorithms import make_agent
from mimoq_jax.config import Config
from mimoq_jax.data.replay import BATCH_KEYS


def synthetic_data(size: int, obs_dim: int, act_dim: int, seed: int = 0
                   ) -> dict[str, jax.Array]:
    """A device-resident dataset with the batch keys: normal observations and rewards,
    uniform actions in (-1, 1), no terminals. Speed does not depend on the values."""
    rng = np.random.default_rng(seed)
    arrays = {"observations": rng.normal(size=(size, obs_dim)),
              "actions": rng.uniform(-1.0, 1.0, size=(size, act_dim)),
              "rewards": rng.normal(size=(size,)),
              "next_observations": rng.normal(size=(size, obs_dim)),
              "terminals": np.zeros((size,))}
    return {k: jnp.asarray(arrays[k], jnp.float32) for k in BATCH_KEYS}


def with_episodes(data: dict[str, jax.Array], length: int = 1000) -> dict[str, np.ndarray]:
    """``data`` on the host with ``timeouts`` closing an episode every ``length`` rows:
    what an agent's data transforms (state and reward statistics) are read from."""
    host = {k: np.asarray(v) for k, v in data.items()}
    rows = host["rewards"].shape[0]
    host["timeouts"] = (np.arange(rows) % length == length - 1).astype(np.float32)
    return host


def build_agent(config: Config, obs_dim: int, act_dim: int, data: dict | None = None):
    """The agent a config names, through the algorithm registry; ``data`` (a transition
    dict with ``timeouts``) for the transforms it switches on."""
    return make_agent(config, obs_dim, act_dim, data)


# The algorithm of each critic a variant names: MIMO-Q's rank-one critic, SAC-N's ensemble.
ALGO_OF_CRITIC = {"mimo": "mimoq", "ensemble": "sac_n"}


def variant_config(settings: Settings, critic: str, batching: str, k: int,
                   **overrides: Any) -> Config:
    """The config of one benchmark variant (``split`` rounds B to a multiple of K)."""
    batch = (profiling.split_batch_size(settings.batch_size, k) if batching == "split"
             else settings.batch_size)
    return Config(algo=ALGO_OF_CRITIC[critic], num_members=k, batching=batching, batch_size=batch,
                  hidden_dims=settings.hidden, actor_hidden_dims=settings.hidden,
                  policy_freq=settings.policy_freq,
                  **{"critic_layer_norm": settings.critic_layer_norm, **overrides})


@functools.lru_cache(maxsize=None)
def _jitted_init(agent) -> Callable:
    # One jitted init per (hashable) agent: a fresh jax.jit(agent.init) would recompile.
    return jax.jit(agent.init)


def fresh_state(agent, seed: int = 0):
    """One un-seeded state whose leaves are distinct buffers."""
    return _jitted_init(agent)(jax.random.PRNGKey(seed))


class TrainPath:
    """The training loop's update path for S seeds of one agent: ``init_seeds``, a
    ``SeedRunner`` running the loop's chunk (``seeds.masked_update_n``) with the backend's
    default seed strategy unless given, its placed copy of the dataset (``placed``: one
    already placed for that strategy, shared), and after every call the vmapped
    diagnostics on a fixed batch.

    ``analyse(n)`` compiles the executable the runner will use, for XLA's cost and memory
    analysis (with the benchmark's compilation cache the runner then loads it)."""

    def __init__(self, agent, data: dict, num_seeds: int = 1, strategy: str = "auto",
                 devices: list | None = None, placed: Any = None, diag_batch: int = 256):
        self.agent, self.num_seeds = agent, num_seeds
        self.runner = seeds_lib.SeedRunner(agent, strategy, devices)
        self.keys = seeds_lib.seed_keys(0, num_seeds)
        state = seeds_lib.init_seeds(agent, self.keys)
        # As the loop places them (the seed axis sharded when several devices share it).
        self.state, self.placed = ((state, placed) if placed is not None
                                   else self.runner.place(state, data))
        local = self.runner.first_copy(self.placed)
        rows = np.random.default_rng(0).choice(data["rewards"].shape[0],
                                               min(diag_batch, data["rewards"].shape[0]),
                                               replace=False)
        self.diag_batch = {k: v[rows] for k, v in local.items()}
        self.diagnostics = seeds_lib.vmapped_diagnostics(agent)

    def analyse(self, num_steps: int) -> tuple[Any, Any, float, float]:
        """``(lowered, compiled, lower_s, compile_s)`` of one chunk call of the runner's:
        the un-vmapped per-seed function on its first device, or the vmapped one."""
        n = np.int32(num_steps)
        if self.runner.strategy == "per_seed":
            fn = seeds_lib.one_seed_chunk(self.agent, num_steps)
            row = jax.device_put(seeds_lib.unstack(self.state, 0), self.runner.devices[0])
            return timed_compile(fn, row, self.placed[0], n)
        return timed_compile(seeds_lib.vmapped_chunk(self.agent, num_steps), self.state,
                             self.placed, n)

    def runner_of(self, name: str, num_steps: int, diagnostics: bool = True) -> Runner:
        """``num_steps`` updates of every seed per call (``units`` = updates summed over
        seeds), then the diagnostics, as the training loop does after each chunk."""
        holder = [self.state]

        def call():
            state, _ = self.runner.chunk(holder[0], self.placed, num_steps, num_steps)
            if diagnostics:
                jax.device_get(self.diagnostics(state, self.diag_batch, self.keys))
            holder[0] = jax.block_until_ready(state)

        return Runner(name, call, num_steps * self.num_seeds)
