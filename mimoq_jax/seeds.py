"""Many seeds in one process: ``jax.vmap`` over a leading seed axis of the train state,
and the same axis sharded over devices with ``jax.sharding``.

Every leaf of a seeded state has shape ``(S, ...)`` except ``step``, which all seeds share:
keeping it unbatched keeps the lazy actor ``lax.cond`` a real branch under vmap (a batched
predicate would turn it into a select that runs the actor step every time).
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from mimoq_jax.agent import MIMOQ, Metrics, TrainState


def state_axes(state: TrainState) -> TrainState:
    """vmap axes of a seeded state: 0 for every leaf, ``None`` for the shared step."""
    return jax.tree.map(lambda _: 0, state).replace(step=None)


def _axes_for(agent: MIMOQ) -> TrainState:
    return state_axes(jax.eval_shape(agent.init, jax.random.PRNGKey(0)))


def init_seeds(agent: MIMOQ, keys: jax.Array, **hparams: jax.Array) -> TrainState:
    """One state per key: ``keys (S, 2)``; each hparam (``beta``, ``actor_lr``, ...) is
    ``(S,)`` -- a sweep is a seeds x values grid flattened into S."""
    names = sorted(hparams)
    init = lambda key, *values: agent.init(key, **dict(zip(names, values)))
    return jax.jit(jax.vmap(init, in_axes=(0,) + (0,) * len(names),
                            out_axes=_axes_for(agent)))(keys, *(jnp.asarray(hparams[n])
                                                                for n in names))


def seed_keys(seed: int, num_seeds: int) -> jax.Array:
    """``num_seeds`` independent keys from one integer seed."""
    return jax.random.split(jax.random.PRNGKey(seed), num_seeds)


def vmapped_update(agent: MIMOQ) -> Callable[[TrainState, dict], tuple[TrainState, Metrics]]:
    """``update`` over seeds; the batch has a seed axis too: ``(S, B, ...)``."""
    axes = _axes_for(agent)
    return jax.jit(jax.vmap(agent.update, in_axes=(axes, 0), out_axes=(axes, 0)))


def vmapped_update_n(agent: MIMOQ, num_steps: int
                     ) -> Callable[[TrainState, dict], tuple[TrainState, Metrics]]:
    """``update_n`` over seeds; one dataset, shared by every seed (each samples its own
    batches with its own key). Metrics come back ``(S,)`` each. The state is not donated:
    a Ctrl-C between the call and the assignment must still find the old state readable."""
    axes = _axes_for(agent)
    fn = jax.vmap(lambda s, d: agent.update_n(s, d, num_steps), in_axes=(axes, None),
                  out_axes=(axes, 0))
    return jax.jit(fn)


def vmapped_act(agent: MIMOQ) -> Callable[[object, jax.Array], jax.Array]:
    """Deterministic actions for every seed: ``actor_params (S, ...)``, ``obs (S, E, o)``
    -> ``(S, E, a)``."""
    return jax.jit(jax.vmap(agent.act))


def vmapped_diagnostics(agent: MIMOQ) -> Callable[[TrainState, dict, jax.Array], Metrics]:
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
