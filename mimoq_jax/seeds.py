"""The scanned chunk of updates, and many seeds in one process: ``jax.vmap`` over a
leading seed axis of the train state, and the same axis sharded over devices with
``jax.sharding``. ``SeedRunner`` is the one place that puts states and data on devices.

A chunk (``masked_update_n``) is ``size`` scan iterations of which the first ``n_active``
(a traced scalar, ``<= size``) sample a batch and run ``agent.update`` and the rest skip.
So one executable serves every chunk length up to its size -- the loop can cut a chunk at
any evaluation or checkpoint step without compiling a new size (``mimoq_jax.chunks`` picks
the size by time). The skip is a ``lax.cond`` on an unbatched predicate, so it stays a
real branch under ``vmap`` too, and the per-step numbers do not depend on how steps are
cut into chunks (a resumed run equals an uninterrupted one). A chunk hands back every
step's metrics, not their mean: ``mimoq_jax.windows`` adds them up over fixed step
windows, so the records do not depend on the cut either.

Every leaf of a seeded state has shape ``(S, ...)`` except ``step``, which all seeds share:
keeping it unbatched keeps the lazy actor ``lax.cond`` a real branch under vmap (a batched
predicate would turn it into a select that runs the actor step every time).
"""

from __future__ import annotations

import functools
import operator
from typing import Any, Callable, Literal

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from mimoq_jax.algorithms.common import Metrics, skip_branch
from mimoq_jax.data.replay import agent_batch_keys, sample_batch, to_device

# Any agent of ``mimoq_jax.algorithms`` and its (flax.struct) train state.
Agent = Any
TrainState = Any


def masked_update_n(agent: Any, state: Any, data: dict, n_active: jax.Array | int,
                    size: int) -> tuple[Any, Metrics]:
    """The first ``n_active`` of ``size`` updates, each on ``agent.config.batch_size`` rows
    sampled on device from ``data`` (a dict of device arrays with the batch keys, possibly
    ``replay.FILLED_KEY``) with a key split off ``state.key``.

    Returns the state and every step's metrics ``(size, ...)`` (zeros past ``n_active``),
    with ``nonfinite``: 1.0 on a step where one of ``agent.FINITE`` is not finite. A
    Python int ``n_active == size`` (every step runs: collection's chunks) leaves the
    skip branch out.
    """

    def one(s):
        key, sample_key = jax.random.split(s.key)
        batch = sample_batch(sample_key, data, agent.config.batch_size)
        s, info = agent.update(s.replace(key=key), batch)
        broken = functools.reduce(operator.or_, [~jnp.isfinite(info[n]) for n in agent.FINITE])
        return s, {**info, "nonfinite": broken.astype(jnp.float32)}

    if isinstance(n_active, int) and n_active == size:
        return jax.lax.scan(lambda s, _: one(s), state, None, length=size)
    skip = skip_branch(jax.eval_shape(one, state)[1])
    return jax.lax.scan(lambda s, i: jax.lax.cond(i < n_active, one, skip, s), state,
                        jnp.arange(size))


def state_axes(state: TrainState) -> TrainState:
    """vmap axes of a seeded state: 0 for every leaf, ``None`` for the shared step."""
    return jax.tree.map(lambda _: 0, state).replace(step=None)


def _axes_for(agent: Agent) -> TrainState:
    return state_axes(jax.eval_shape(agent.init, jax.random.PRNGKey(0)))


# The jitted functions below are made once per (agent, size): agents are frozen, hashable
# dataclasses, so a second ``train`` of an equal agent in the same process (a sweep of runs,
# a resumed run, the test suite) finds the same jitted function and neither traces nor
# compiles again. A fresh jax.jit per call would trace and lower every time, and compile
# unless the persistent cache holds the executable.
@functools.lru_cache(maxsize=None)
def _jitted_init(agent: Agent, names: tuple[str, ...]) -> Callable:
    init = lambda key, *values: agent.init(key, **dict(zip(names, values)))
    return jax.jit(jax.vmap(init, in_axes=(0,) + (0,) * len(names),
                            out_axes=_axes_for(agent)))


def init_seeds(agent: Agent, keys: jax.Array, **hparams: jax.Array) -> TrainState:
    """One state per key: ``keys (S, 2)``; each hparam (``beta``, ``actor_lr``, ...) is
    ``(S,)`` -- a sweep is a seeds x values grid flattened into S."""
    names = tuple(sorted(hparams))
    return _jitted_init(agent, names)(keys, *(jnp.asarray(hparams[n]) for n in names))


def seed_keys(seed: int, num_seeds: int) -> jax.Array:
    """``num_seeds`` independent keys from one integer seed."""
    return jax.random.split(jax.random.PRNGKey(seed), num_seeds)


@functools.lru_cache(maxsize=None)
def one_seed_chunk(agent: Agent, size: int
                   ) -> Callable[[TrainState, dict, jax.Array], tuple[TrainState, Metrics]]:
    """``masked_update_n(agent, ., data, n_active, size)`` jitted for one un-seeded
    state (the ``per_seed`` strategy's call)."""
    return jax.jit(lambda s, d, n: masked_update_n(agent, s, d, n, size))


@functools.lru_cache(maxsize=None)
def vmapped_chunk(agent: Agent, size: int
                  ) -> Callable[[TrainState, dict, jax.Array], tuple[TrainState, Metrics]]:
    """``masked_update_n(agent, ., data, n_active, size)`` over seeds; one dataset, shared
    by every seed (each samples its own batches with its own key). Metrics come back
    ``(S, size, ...)``. The state is not donated: a Ctrl-C between the call and the
    assignment must still find the old state readable."""
    axes = _axes_for(agent)
    fn = jax.vmap(lambda s, d, n: masked_update_n(agent, s, d, n, size),
                  in_axes=(axes, None, None), out_axes=(axes, 0))
    return jax.jit(fn)


@functools.lru_cache(maxsize=None)
def vmapped_act(agent: Agent) -> Callable[[object, jax.Array], jax.Array]:
    """Deterministic actions for every seed: ``actor_params (S, ...)``, ``obs (S, E, o)``
    -> ``(S, E, a)``."""
    return jax.jit(jax.vmap(agent.act))


@functools.lru_cache(maxsize=None)
def vmapped_diagnostics(agent: Agent) -> Callable[[TrainState, dict, jax.Array], Metrics]:
    """``diagnostics`` over seeds on one shared batch; ``keys (S, 2)``."""
    return jax.jit(jax.vmap(agent.diagnostics, in_axes=(_axes_for(agent), None, 0)))


def seed_mesh(devices: list | None = None) -> Mesh:
    """A 1-D mesh named ``seed`` over the given (default: all) devices."""
    return Mesh(np.asarray(devices if devices is not None else jax.devices()), ("seed",))


def shard_seeds(state: TrainState, mesh: Mesh) -> TrainState:
    """Place the seed axis across the mesh (S must divide by its size); the shared step is
    replicated. A jitted vmapped update then runs each device's seeds where they live."""
    num_seeds = jax.tree.leaves(state.key)[0].shape[0]
    if num_seeds % mesh.size:
        raise ValueError(f"{num_seeds} seeds cannot be split evenly over {mesh.size} devices")
    by_seed = NamedSharding(mesh, PartitionSpec("seed"))
    sharded = jax.tree.map(lambda x: jax.device_put(x, by_seed), state.replace(step=None))
    return sharded.replace(step=jax.device_put(state.step, NamedSharding(mesh, PartitionSpec())))


def replicate(tree, mesh: Mesh):
    """Copy a pytree (the dataset) to every device of the mesh."""
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec()))


SeedStrategy = Literal["auto", "vmap", "per_seed"]


def default_strategy() -> str:
    """``per_seed`` on a CPU, ``vmap`` elsewhere.

    On XLA's CPU backend a vmapped seed axis turns every GEMM into a batched dot that runs
    at about half the speed of a plain one (one vmapped seed cost 2x an unvmapped update
    here), while un-vmapped per-seed calls spread over host devices run side by side. On an
    accelerator the vmapped call is the one that fills the chip.
    """
    return "per_seed" if jax.default_backend() == "cpu" else "vmap"


def unstack(state: TrainState, row: int) -> TrainState:
    """Row ``row`` of a seeded state, as a plain (un-seeded) state."""
    return jax.tree.map(lambda x: x[row], state.replace(step=None)).replace(step=state.step)


def stack(states: list[TrainState]) -> TrainState:
    """The inverse of ``unstack`` over all rows: a seeded state on the default device."""
    step = states[0].step
    host = [jax.device_get(s.replace(step=None)) for s in states]
    stacked = jax.tree.map(lambda *xs: jnp.asarray(np.stack(xs)), *host)
    return stacked.replace(step=jnp.asarray(jax.device_get(step)))


class SeedRunner:
    """Chunks of updates (``masked_update_n``) for a seeded state ``(S, ...)``, by
    the strategy that pays on the backend, on this runner's devices (default: this
    process's).

    ``vmap``: one jitted, vmapped call, the seed axis sharded over the devices when there
    are several and the rows divide evenly by them. ``per_seed``: each row runs the
    un-vmapped chunk as its own call, rows dealt round-robin over the devices and
    dispatched asynchronously, so rows on different host devices run at the same time.
    Both give the same numbers (tested).

    ``place(state, data)`` once, then ``chunk(state, placed, n_active, size)``; one
    executable is compiled per distinct ``size`` (and, for ``per_seed``, per device).
    """

    def __init__(self, agent: Agent, strategy: SeedStrategy = "auto",
                 devices: list | None = None):
        self.agent = agent
        self.strategy = default_strategy() if strategy == "auto" else strategy
        if self.strategy not in ("vmap", "per_seed"):
            raise ValueError(f"unknown seed strategy {strategy!r}; expected auto, vmap or "
                             "per_seed")
        self.devices = list(devices) if devices is not None else jax.local_devices()

    def place(self, state: TrainState, data: dict) -> tuple[TrainState, Any]:
        """The seeded state and the dataset (a transition dict, host or device) where the
        strategy reads them: for ``vmap`` both sharded / replicated over a seed mesh of the
        devices when the rows divide evenly by several, else on the first device; for
        ``per_seed`` a copy of the dataset per device (each row is moved per call). The
        dataset holds the batch keys the agent reads (``replay.agent_batch_keys``)."""
        data = to_device(data, agent_batch_keys(self.agent))
        rows = jax.tree.leaves(state.key)[0].shape[0]
        if self.strategy == "per_seed":
            return state, [jax.device_put(data, d) for d in self.devices]
        if len(self.devices) > 1 and rows % len(self.devices) == 0:
            mesh = seed_mesh(self.devices)
            return shard_seeds(state, mesh), replicate(data, mesh)
        return state, jax.device_put(data, self.devices[0])

    def first_copy(self, placed: Any) -> dict:
        """One copy of a dataset ``place`` returned (the one a diagnostics batch reads)."""
        return placed[0] if self.strategy == "per_seed" else placed

    def _fn(self, size: int) -> Callable:
        if self.strategy == "vmap":
            return vmapped_chunk(self.agent, size)
        return one_seed_chunk(self.agent, size)

    def chunk(self, state: TrainState, placed: Any, n_active: int, size: int
              ) -> tuple[TrainState, dict[str, np.ndarray]]:
        """``n_active`` updates of every row in the executable of ``size`` steps: the new
        state (computed) and every step's metrics on the host, ``(S, size, ...)`` (the
        steps past ``n_active`` did not run)."""
        fn, n = self._fn(size), np.int32(n_active)
        if self.strategy == "vmap":
            state, metrics = fn(state, placed, n)
        else:
            outs = []
            for row in range(jax.tree.leaves(state.key)[0].shape[0]):  # dispatch all first
                dev = row % len(self.devices)
                outs.append(fn(jax.device_put(unstack(state, row), self.devices[dev]),
                               placed[dev], n))
            state = stack([o[0] for o in outs])
            metrics = {k: np.stack([np.asarray(o[1][k]) for o in outs]) for k in outs[0][1]}
        state = jax.block_until_ready(state)
        return state, {k: np.asarray(v) for k, v in jax.device_get(metrics).items()}
