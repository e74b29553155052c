"""The losses of MIMO-Q (paper §4) and the min-head machinery, as pure functions.

Shapes: ``B`` batch rows, ``K`` members; critic outputs are ``(K, N)`` (member axis first).
"""

from __future__ import annotations

import math
import statistics
from typing import Callable

import jax
import jax.numpy as jnp

from mimoq_jax.networks import tile_members

CriticApply = Callable[..., jax.Array]


def critic_target(reward: jax.Array, terminal: jax.Array, next_q_min: jax.Array,
                  next_log_prob: jax.Array, alpha: jax.Array, gamma: float,
                  entropy_bonus: bool = True) -> jax.Array:
    """``y = r + gamma (1 - done) [min_k Qbar_k(s', a') - alpha log pi(a'|s')]``, all ``(B,)``.

    ``terminal`` is the true terminal only (D4RL ``terminals``): a time-out still bootstraps.
    """
    soft_value = next_q_min - alpha * next_log_prob if entropy_bonus else next_q_min
    return reward + gamma * (1.0 - terminal) * soft_value


def critic_loss(q: jax.Array, target: jax.Array) -> jax.Array:
    """Every member regresses to the same target: sum over members of each member's MSE.

    ``q, target: (K, N)``. Summing (as CORL's SAC-N / EDAC do) gives each member the
    gradient it would get if trained alone.
    """
    return jnp.sum(jnp.mean((q - target) ** 2, axis=1))


def actor_loss(alpha: jax.Array, log_prob_pi: jax.Array, q_min_pi: jax.Array,
               log_prob_data: jax.Array, beta: jax.Array) -> jax.Array:
    """``E[alpha log pi(a'|s) - min_k Q_k(s, a') - beta log pi(a|s)]``; inputs ``(B,)``."""
    return jnp.mean(alpha * log_prob_pi - q_min_pi - beta * log_prob_data)


def temperature_loss(log_alpha: jax.Array, log_prob_pi: jax.Array,
                     target_entropy: jax.Array) -> jax.Array:
    """SAC temperature loss ``-log_alpha E[log pi + target_entropy]`` (policy term fixed)."""
    return -log_alpha * jnp.mean(jax.lax.stop_gradient(log_prob_pi) + target_entropy)


def min_over_heads(apply_fn: CriticApply, params, obs: jax.Array, act: jax.Array,
                   num_members: int, argmin_backward: bool = True
                   ) -> tuple[jax.Array, jax.Array]:
    """``min_k Q_k(s, a)`` per row, ``obs (B, o)``, ``act (B, a)`` -> ``((B,), q_all (K, B))``.

    With ``argmin_backward`` the K-head forward runs under ``stop_gradient`` and only the
    arg-min member is recomputed (B rows, fast weights gathered per row) with gradients:
    the same value and gradient as ``jnp.min``, at about one member's backward cost.
    ``q_all`` is returned for diagnostics and carries no gradient in that mode.
    """
    if not argmin_backward or num_members == 1:  # one head: nothing to pick
        q_all = apply_fn(params, tile_members(obs, num_members), tile_members(act, num_members))
        return jnp.min(q_all, axis=0), q_all
    q_all = jax.lax.stop_gradient(apply_fn(
        jax.lax.stop_gradient(params), tile_members(obs, num_members),
        tile_members(jax.lax.stop_gradient(act), num_members)))
    k_star = jnp.argmin(q_all, axis=0)
    return apply_fn(params, obs, act, member_idx=k_star), q_all


def royston_coefficient(num_members: int) -> float:
    """``Phi^-1((K - pi/8) / (K - pi/4 + 1))``: ``E[min of K draws] ~ mu - c sigma``.

    How pessimistic the min over K heads is, in standard deviations (0 for K = 1).
    """
    if num_members < 1:
        raise ValueError(f"K must be >= 1, got {num_members}")
    p = (num_members - math.pi / 8) / (num_members - math.pi / 4 + 1)
    return statistics.NormalDist().inv_cdf(p)
