"""What the comparisons run on: synthetic device data, agents, seeded states, and the
training loop's own update path wrapped as something to time."""

from __future__ import annotations

import functools
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from mimoq_jax import profiling, seeds as seeds_lib
from mimoq_jax.benchmarking.settings import Settings
from mimoq_jax.benchmarking.timing import Runner, timed_compile
from mimoq_jax.chunks import MaskedChunks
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
    """The agent a config names, through the algorithm registry where there is one;
    ``data`` (a transition dict with ``timeouts``) for the transforms it switches on."""
    try:
        from mimoq_jax.algorithms import make_agent
    except ImportError:  # only MIMO-Q (and its ensemble critic) exists
        from mimoq_jax.agent import MIMOQ
        return MIMOQ(config, obs_dim, act_dim)
    return make_agent(config, obs_dim, act_dim, data)


def variant_config(settings: Settings, critic: str, batching: str, k: int,
                   **overrides: Any) -> Config:
    """The config of one benchmark variant (``split`` rounds B to a multiple of K)."""
    batch = (profiling.split_batch_size(settings.batch_size, k) if batching == "split"
             else settings.batch_size)
    return Config(critic=critic, num_members=k, batching=batching, batch_size=batch,
                  hidden_dims=settings.hidden, actor_hidden_dims=settings.hidden,
                  policy_freq=settings.policy_freq, **overrides)


@functools.lru_cache(maxsize=None)
def _jitted_init(agent) -> Callable:
    # One jitted init per (hashable) agent: a fresh jax.jit(agent.init) would recompile.
    return jax.jit(agent.init)


def fresh_state(agent, seed: int = 0):
    """One un-seeded state whose leaves are distinct buffers."""
    return _jitted_init(agent)(jax.random.PRNGKey(seed))


class TrainPath:
    """The training loop's update path for S seeds of one agent: ``init_seeds``, a
    ``SeedRunner`` over the loop's chunk executable (``chunks.MaskedChunks``: a chunk of
    ``n`` steps runs ``n`` single-step ``update_n`` calls inside one scan), the backend's
    default seed strategy unless given, its placed copy of the dataset, and after every
    call the vmapped diagnostics on a fixed batch.

    ``analyse(n)`` compiles the executable the runner will use, for XLA's cost and memory
    analysis (with the benchmark's compilation cache the runner then loads it)."""

    def __init__(self, agent, data: dict, num_seeds: int = 1, strategy: str = "auto",
                 devices: list | None = None, placed: Any = None, diag_batch: int = 256,
                 shard: bool = False):
        self.agent, self.num_seeds = agent, num_seeds
        self.chunked = MaskedChunks(agent)
        self.runner = seeds_lib.SeedRunner(self.chunked, strategy, devices)
        self.keys = seeds_lib.seed_keys(0, num_seeds)
        self.state = seeds_lib.init_seeds(agent, self.keys)
        if shard:  # the seed axis sharded over the devices, as the loop does on a mesh
            mesh = seeds_lib.seed_mesh(self.runner.devices)
            self.state = seeds_lib.shard_seeds(self.state, mesh)
            placed = seeds_lib.replicate(data, mesh)
        self.placed = placed if placed is not None else self.runner.put_data(data)
        local = self.placed[0] if self.runner.strategy == "per_seed" else self.placed
        rows = np.random.default_rng(0).choice(data["rewards"].shape[0],
                                               min(diag_batch, data["rewards"].shape[0]),
                                               replace=False)
        self.diag_batch = {k: v[rows] for k, v in local.items()}
        self.diagnostics = seeds_lib.vmapped_diagnostics(agent)

    def call_data(self, num_steps: int) -> Any:
        """The data argument of a chunk of ``num_steps`` active steps, as the loop passes
        it: ``(data, n)`` (one per device for ``per_seed``)."""
        n = np.int32(num_steps)
        if self.runner.strategy == "per_seed":
            return [(d, n) for d in self.placed]
        return (self.placed, n)

    def analyse(self, num_steps: int) -> tuple[Any, Any, float, float]:
        """``(lowered, compiled, lower_s, compile_s)`` of one ``update_n`` call of the
        runner's: the un-vmapped per-seed function on its first device, or the vmapped one."""
        data = self.call_data(num_steps)
        if self.runner.strategy == "per_seed":
            fn = jax.jit(lambda s, d: self.chunked.update_n(s, d, num_steps))
            row = jax.device_put(seeds_lib.unstack(self.state, 0), self.runner.devices[0])
            return timed_compile(fn, row, data[0])
        return timed_compile(seeds_lib.vmapped_update_n(self.chunked, num_steps),
                             self.state, data)

    def runner_of(self, name: str, num_steps: int, diagnostics: bool = True) -> Runner:
        """``num_steps`` updates of every seed per call (``units`` = updates summed over
        seeds), then the diagnostics, as the training loop does after each chunk."""
        holder, data = [self.state], self.call_data(num_steps)

        def call():
            state, metrics = self.runner.update_n(holder[0], data, num_steps)
            jax.device_get(metrics)
            if diagnostics:
                jax.device_get(self.diagnostics(state, self.diag_batch, self.keys))
            holder[0] = jax.block_until_ready(state)

        return Runner(name, call, num_steps * self.num_seeds)
