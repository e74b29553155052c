"""MIMO-Q (Nguyen et al. 2024) and SAC-N (An et al. 2021): the min-head critic step.

Every one of the K heads regresses to the same target

    y = r + gamma (1 - d) (min_k Qbar_k(s', a') - alpha log pi(a'|s')),   a' ~ pi(s')

(the entropy term per ``config.entropy_bonus``), summing the members' mean squared errors.
Member k sees the whole batch (``batching="tile"``) or its own rows ``k B/K ... (k+1) B/K
- 1`` (``"split"``); the target's min always needs every head at ``(s', a')``. MIMO-Q's K
heads are one rank-one MIMO network, SAC-N's K separate networks (``config.critic_of``);
the actor step, ``min_k Q_k(s, a') - alpha log pi(a'|s) + beta log pi(a|s)``, is
``SACAgent.actor_step`` (beta = 0 for SAC-N).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mimoq_jax import losses
from mimoq_jax.agent import (Algorithm, Metrics, SACAgent, TrainState, apply_critic_grads,
                             critic_info)
from mimoq_jax.networks import sample_action, split_members, tile_members


def min_target(agent: SACAgent, state: TrainState, batch: dict, key: jax.Array
               ) -> jax.Array:
    """``y``, ``(B,)``: the min over the target critic's heads at ``(s', a')``, ``a'``
    drawn with ``key``."""
    c, k = agent.config, agent.config.num_members
    mean, log_std = agent.actor.apply(state.actor_params, batch["next_observations"])
    next_act, next_log_prob = sample_action(key, mean, log_std)
    next_q = agent.critic.apply(state.target_critic_params,
                                tile_members(batch["next_observations"], k),
                                tile_members(next_act, k))  # (K, B)
    return losses.critic_target(batch["rewards"], batch["terminals"],
                                jnp.min(next_q, axis=0), next_log_prob,
                                jnp.exp(state.log_alpha), c.gamma, c.entropy_bonus)


def critic_step(agent: SACAgent, state: TrainState, batch: dict, key: jax.Array
                ) -> tuple[TrainState, Metrics]:
    """One Adam step of every head on ``sum_k mean (Q_k(s, a) - y)^2``."""
    k = agent.config.num_members
    target = min_target(agent, state, batch, key)
    members = tile_members if agent.config.batching == "tile" else split_members
    obs, act = members(batch["observations"], k), members(batch["actions"], k)
    y = members(target, k)

    def loss_fn(critic_params):
        q = agent.critic.apply(critic_params, obs, act)  # (K, N)
        return losses.critic_loss(q, y), q

    (loss, q), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.critic_params)
    return apply_critic_grads(agent, state, grads), critic_info(loss, q, target)


MIMOQ = Algorithm(algos=("mimoq", "sac_n"), critic_step=critic_step)
