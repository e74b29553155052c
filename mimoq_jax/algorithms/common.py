"""What BC, TD3-BC and IQL are made of beyond ``mimoq_jax.agent``'s pieces.

Each is a frozen dataclass of ``config``, shapes and the dataset's ``DataStats`` with the
agents' protocol -- ``init(key, **sweepable)``, a pure ``update(state, batch)``,
``act(actor_params, obs, key=None)``, ``diagnostics`` and a ``flax.struct`` state with
``actor_params``, ``key``, a shared int32 ``step`` and an ``hparams`` leaf -- built from
these functions.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from mimoq_jax import losses
from mimoq_jax.agent import Metrics, Params, apply_critic_grads, as_f32, check_algo, critic_info
from mimoq_jax.config import Config
from mimoq_jax.networks import tile_members


def check_config(agent: Any) -> None:
    """A baseline's ``__post_init__``: its config valid and one of its ``ALGOS``."""
    agent.config.validate()
    check_algo(type(agent).__name__, agent.config, agent.ALGOS)


def deterministic_act(agent: Any, actor_params: Params, obs: jax.Array,
                      key: jax.Array | None = None) -> jax.Array:
    """``act`` of an agent with a deterministic actor: ``pi(s)`` of raw observations
    ``(..., o)`` (normalised by the agent's ``stats`` first). A key is accepted (the agents'
    protocol) and changes nothing."""
    del key
    return agent.actor.apply(actor_params, agent.stats.normalize_obs(obs))


def pick(hparams: dict, config: Config, name: str) -> jax.Array:
    """``hparams[name]`` (possibly traced) when given, else the ``Config`` field ``name``."""
    return as_f32(hparams.get(name), getattr(config, name))


def hparams_leaf(cls: type, config: Config, hparams: dict) -> Any:
    """The ``flax.struct`` hparams ``cls`` of a fresh state, each field ``pick``ed."""
    return cls(**{f.name: pick(hparams, config, f.name) for f in dataclasses.fields(cls)})


def behaviour_mse(policy_action: jax.Array, action: jax.Array) -> jax.Array:
    """``mean_(b,j) (pi(s_b)_j - a_bj)^2`` over ``(B, a)``: the element mean, as PyTorch's
    ``F.mse_loss`` (BC's loss, TD3-BC's BC term)."""
    return jnp.mean((policy_action - action) ** 2)


def q_heads(critic: nn.Module, params: Params, obs: jax.Array, act: jax.Array) -> jax.Array:
    """Every head of a K-member critic on the same rows: ``obs (B, o)``, ``act (B, a)`` ->
    ``(K, B)``."""
    k = critic.num_members
    return critic.apply(params, tile_members(obs, k), tile_members(act, k))


def regress_critic(agent: Any, state: Any, batch: dict, target: jax.Array
                   ) -> tuple[Any, Metrics]:
    """One Adam step of every head of ``agent.critic`` towards ``target (B,)``:
    ``sum_k mean_b (Q_k(s, a) - y)^2`` (``losses.critic_loss``); ``state`` holds
    ``critic_params`` and ``critic_opt_state``. Returns the critic metrics too."""

    def loss_fn(critic_params):
        q = q_heads(agent.critic, critic_params, batch["observations"], batch["actions"])
        return losses.critic_loss(q, jnp.broadcast_to(target, q.shape)), q

    (loss, q), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.critic_params)
    return apply_critic_grads(agent, state, grads), critic_info(loss, q, target)


def init_critic(critic: nn.Module, key: jax.Array, obs_dim: int, act_dim: int) -> Params:
    """Parameters of a K-member critic for ``(obs_dim,)`` observations, ``(act_dim,)``
    actions."""
    k = critic.num_members
    return critic.init(key, jnp.zeros((k, 1, obs_dim)), jnp.zeros((k, 1, act_dim)))
