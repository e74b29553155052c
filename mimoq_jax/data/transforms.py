"""Data-dependent transforms an agent owns: state normalisation and reward scaling.

Both are fixed numbers read once from the dataset (``data_stats``) and kept in a small,
hashable ``DataStats`` on the agent, so ``update`` applies them to every batch it trains
on and ``act`` to every observation it is given -- evaluation and checkpoints see the
same agent and need no change.

* State normalisation (TD3-BC, Fujimoto & Gu 2021): ``s -> (s - mean) / (std + 1e-3)``
  with the mean and (population) std of the dataset's observations, per dimension; the
  same for ``s'``.
* Reward scaling (the D4RL locomotion convention of IQL's and CORL's code):
  ``r -> r * 1000 / (max episode return - min episode return)``, episodes split where
  ``terminals`` or ``timeouts`` is set, rows after the last end left out
  (``mimoq_jax.data.dataset_returns``).

A transform that is off is no operation at all: the batch and observations are returned
as they came, so an agent with both off computes exactly what it computed before.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from mimoq_jax.data.d4rl import dataset_returns
from mimoq_jax.errors import UserError

STD_EPS = 1e-3  # added to the std (TD3-BC's code), so a constant dimension stays finite
RETURN_SPAN = 1000.0  # the scaled rewards' return range (IQL: * 1000; CORL: * max steps)


@dataclasses.dataclass(frozen=True)
class DataStats:
    """The dataset's numbers behind the transforms (``None``: that transform is off).

    ``obs_mean``, ``obs_std`` ``(o,)`` as tuples of floats (hashable, so an agent holding
    them stays a static jit argument), ``obs_std`` already including ``STD_EPS``;
    ``reward_scale`` the factor rewards are multiplied by.
    """

    obs_mean: tuple[float, ...] | None = None
    obs_std: tuple[float, ...] | None = None
    reward_scale: float | None = None

    def normalize_obs(self, obs: jax.Array) -> jax.Array:
        """``obs (..., o)`` in the normalised coordinates the agent trains in."""
        if self.obs_mean is None:
            return obs
        mean = jnp.asarray(self.obs_mean, jnp.float32)
        std = jnp.asarray(self.obs_std, jnp.float32)
        return (obs - mean) / std

    def transform_batch(self, batch: Mapping[str, jax.Array]) -> Mapping[str, jax.Array]:
        """A batch (``observations``, ``next_observations``, ``rewards``, ...) as the
        agent trains on it; the same dict when both transforms are off."""
        if self.obs_mean is None and self.reward_scale is None:
            return batch
        out = dict(batch)
        if self.obs_mean is not None:
            out["observations"] = self.normalize_obs(batch["observations"])
            out["next_observations"] = self.normalize_obs(batch["next_observations"])
        if self.reward_scale is not None:
            out["rewards"] = self.scale_rewards(batch["rewards"])
        return out

    def scale_rewards(self, rewards: np.ndarray | jax.Array) -> np.ndarray | jax.Array:
        """``rewards`` (a JAX or NumPy float32 array, any shape) in the agent's reward units,
        the units its Q is in: times ``reward_scale`` in float32; as they came when reward
        scaling is off. A NumPy array stays one (the host's Q bounds use this)."""
        if self.reward_scale is None:
            return rewards
        return rewards * np.float32(self.reward_scale)


def reward_scale(data: Mapping[str, np.ndarray]) -> float:
    """``RETURN_SPAN / (max - min)`` of the dataset's episode returns (see
    ``dataset_returns``: episodes end at ``terminals`` or ``timeouts``; rows after the last
    end, an episode the data cuts off, are left out). A dataset whose episodes all return
    the same (or that holds fewer than two) has no range to scale by: a ``UserError``."""
    returns = dataset_returns(data)
    span = float(np.max(returns) - np.min(returns)) if returns.size else math.nan
    if not np.isfinite(span) or span <= 0:
        raise UserError(f"normalize_rewards needs episodes with different returns; the data "
                        f"has {returns.size} episode(s), return range {span:g} "
                        "(--nonormalize_rewards turns the scaling off)")
    return RETURN_SPAN / span


def data_stats(data: Mapping[str, np.ndarray] | None, normalize_states: bool,
               normalize_rewards: bool) -> DataStats:
    """The ``DataStats`` of the transforms switched on, read from a transition dict
    (``observations (N, o)``; ``rewards``, ``terminals``, ``timeouts (N,)`` for the reward
    scale). ``data`` may be ``None`` only when both are off."""
    if not (normalize_states or normalize_rewards):
        return DataStats()
    if data is None:
        raise ValueError("normalize_states / normalize_rewards need the dataset: pass "
                         "data= to make_agent")
    mean = std = scale = None
    if normalize_states:
        obs = np.asarray(data["observations"], np.float64)
        mean = tuple(float(x) for x in np.float32(obs.mean(axis=0)))
        std = tuple(float(x) for x in np.float32(obs.std(axis=0) + STD_EPS))
    if normalize_rewards:
        scale = reward_scale(data)
    return DataStats(obs_mean=mean, obs_std=std, reward_scale=scale)
