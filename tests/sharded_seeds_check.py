"""Sharded vs unsharded seeds, and the per-seed CPU runner against the vmapped one, on 2
forced host CPU devices (run by tests/test_seeds.py).

Run as ``XLA_FLAGS=--xla_force_host_platform_device_count=2 python tests/sharded_seeds_check.py``;
exits 0 and prints ``OK`` when the sharded run equals the unsharded one and its output
really lives on both devices. Not collected by pytest (no ``test_`` prefix).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mimoq_jax.algorithms import make_agent
from mimoq_jax.config import Config
from mimoq_jax.seeds import SeedRunner, init_seeds, seed_keys, vmapped_chunk


def main() -> None:
    assert len(jax.devices()) == 2, jax.devices()
    agent = make_agent(Config(num_members=3, hidden_dims=(16,), actor_hidden_dims=(16,),
                              batch_size=12), 3, 2)
    rng = np.random.default_rng(0)
    n = 48
    data = {"observations": rng.normal(size=(n, 3)), "actions": rng.uniform(-1, 1, (n, 2)),
            "rewards": rng.normal(size=n), "next_observations": rng.normal(size=(n, 3)),
            "terminals": (np.arange(n) % 5 == 4)}
    data = {k: jnp.asarray(v, jnp.float32) for k, v in data.items()}
    keys = seed_keys(0, 2)
    num_steps = 3

    # Each run gets its own copy of the initial state.
    host_state = jax.tree.map(np.asarray, init_seeds(agent, keys))
    state_plain = jax.tree.map(jnp.asarray, host_state)
    # The runner shards the seed axis over both devices (2 rows, 2 devices).
    runner_vmap = SeedRunner(agent, "vmap")
    state_sharded, placed_sharded = runner_vmap.place(jax.tree.map(jnp.asarray, host_state),
                                                      data)
    for leaf in jax.tree.leaves(state_sharded.replace(step=None)):
        assert len(leaf.sharding.device_set) == 2, leaf.sharding
    fn = vmapped_chunk(agent, num_steps)
    n_active = np.int32(num_steps)
    out_plain, info_plain = fn(state_plain, data, n_active)
    out_sharded, info_sharded = runner_vmap.chunk(state_sharded, placed_sharded, num_steps,
                                                  num_steps)
    jax.block_until_ready((out_plain, out_sharded))

    assert out_sharded.step.shape == () and int(out_sharded.step) == num_steps
    flat_plain = jax.tree_util.tree_leaves_with_path((out_plain, info_plain))
    flat_sharded = jax.tree.leaves((out_sharded, info_sharded))
    assert len(flat_plain) == len(flat_sharded)
    for (path, a), b in zip(flat_plain, flat_sharded):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6,
                                   err_msg=jax.tree_util.keystr(path))
    # Every per-seed output leaf is split over both devices (one seed on each).
    for path, leaf in jax.tree_util.tree_leaves_with_path(out_sharded.replace(step=None)):
        devices = leaf.sharding.device_set
        assert len(devices) == 2, (jax.tree_util.keystr(path), leaf.sharding)
        assert not leaf.sharding.is_fully_replicated, jax.tree_util.keystr(path)
        shards = leaf.addressable_shards
        assert {s.device for s in shards} == set(jax.devices())
        assert all(s.data.shape[0] == 1 for s in shards), jax.tree_util.keystr(path)

    # The CPU path (each seed its own un-vmapped call, seeds dealt over both devices) gives
    # the vmapped path's parameters, over two calls so the shared step carries across.
    runner = SeedRunner(agent, "per_seed")
    state_seed, placed = runner.place(jax.tree.map(jnp.asarray, host_state), data)
    assert {next(iter(jax.tree.leaves(d)[0].devices())) for d in placed} == set(jax.devices())
    state_vmap = jax.tree.map(jnp.asarray, host_state)
    for _ in range(2):
        state_vmap, info_vmap = fn(state_vmap, data, n_active)
        state_seed, info_seed = runner.chunk(state_seed, placed, num_steps, num_steps)
    assert int(state_seed.step) == 2 * num_steps
    flat_vmap = jax.tree_util.tree_leaves_with_path((state_vmap, info_vmap))
    flat_seed = jax.tree.leaves((state_seed, info_seed))
    assert len(flat_vmap) == len(flat_seed)
    for (path, a), b in zip(flat_vmap, flat_seed):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6,
                                   err_msg="per_seed " + jax.tree_util.keystr(path))
    print("OK")


if __name__ == "__main__":
    main()
