"""Device-resident transitions and batch sampling inside jit."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

BATCH_KEYS = ("observations", "actions", "rewards", "next_observations", "terminals")


def to_device(data: dict[str, np.ndarray]) -> dict[str, jax.Array]:
    """The arrays a batch needs, as float32 device arrays (one copy, shared by all seeds)."""
    return {name: jnp.asarray(data[name], jnp.float32) for name in BATCH_KEYS}


def sample_batch(key: jax.Array, data: dict[str, jax.Array], batch_size: int
                 ) -> dict[str, jax.Array]:
    """``batch_size`` rows drawn uniformly with replacement (as D4RL baselines do)."""
    num_rows = data["rewards"].shape[0]
    idx = jax.random.randint(key, (batch_size,), 0, num_rows)
    return {name: value[idx] for name, value in data.items()}
