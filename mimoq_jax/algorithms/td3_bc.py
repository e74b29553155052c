"""TD3+BC (Fujimoto & Gu 2021, "A Minimalist Approach to Offline Reinforcement Learning").

TD3 with a behaviour-cloning term in the actor loss and normalised states. Every step,
each of the K (= 2) critics regresses to the clipped double-Q target with target policy
smoothing:

    a~ = clip(pi_bar(s') + clip(eps, -c, c), -1, 1),    eps ~ N(0, sigma^2)
    y  = r + gamma (1 - d) min_k Q_bar_k(s', a~)
    L_Q(theta) = sum_k E_(s,a)~D [ (Q_k(s, a) - y)^2 ]

and every ``policy_freq`` (= 2) steps the deterministic actor takes one step on

    lambda = alpha / E_s |Q_1(s, pi(s))|          (no gradient through lambda)
    L_pi(phi) = - lambda E_s [ Q_1(s, pi(s)) ] + E_(s,a)~D [ mean_j (pi(s)_j - a_j)^2 ]

after which the target actor and target critics move by Polyak averaging,
``theta_bar <- tau theta + (1 - tau) theta_bar``. ``sigma = policy_noise`` (0.2),
``c = noise_clip`` (0.5), ``alpha = td3bc_alpha`` (2.5), ``tau`` (5e-3); states
``(s - mean) / (std + 1e-3)`` over the dataset (``normalize_states``). As in the authors'
code (``TD3_BC.py``): the actor and target step follows the critic step of the same
update and sees its new critic; the step counter is incremented first, so the first actor
step is the ``policy_freq``-th update; the BC term is the element mean over batch and
action dimensions (``F.mse_loss``).

Source: https://github.com/sfujim/TD3_BC (paper: arXiv 2106.06860).
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import flax.struct as struct
import jax
import jax.numpy as jnp
import optax

from mimoq_jax.algorithms.common import (Metrics, Params, behaviour_mse, check_config,
                                         deterministic_act, deterministic_actor_step,
                                         deterministic_diagnostics, deterministic_init,
                                         lazy_update, q_heads, regress_critic)
from mimoq_jax.config import Config
from mimoq_jax.data.transforms import DataStats
from mimoq_jax.networks import DeterministicActor, EnsembleCritic


@struct.dataclass
class TD3BCHParams:
    td3bc_alpha: jax.Array
    policy_noise: jax.Array
    noise_clip: jax.Array


@struct.dataclass
class TD3BCState:
    actor_params: Params
    target_actor_params: Params
    critic_params: Params
    target_critic_params: Params
    actor_opt_state: optax.OptState
    critic_opt_state: optax.OptState
    hparams: TD3BCHParams
    key: jax.Array
    step: jax.Array  # int32 scalar, shared by all seeds


def smoothed_target_action(next_action: jax.Array, noise: jax.Array, noise_std: jax.Array,
                           noise_clip: jax.Array) -> jax.Array:
    """``clip(pi_bar(s') + clip(noise_std * noise, -noise_clip, noise_clip), -1, 1)``;
    ``next_action``, ``noise ~ N(0, 1)``: ``(B, a)``."""
    eps = jnp.clip(noise_std * noise, -noise_clip, noise_clip)
    return jnp.clip(next_action + eps, -1.0, 1.0)


def actor_loss(q_pi: jax.Array, policy_action: jax.Array, action: jax.Array,
               alpha: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """``-lambda mean(q_pi) + mean((pi - a)^2)`` with ``lambda = alpha / mean|q_pi|`` held
    constant; ``q_pi (B,)``, actions ``(B, a)`` -> ``(loss, lambda, bc term)``."""
    lmbda = alpha / jax.lax.stop_gradient(jnp.mean(jnp.abs(q_pi)))
    bc = behaviour_mse(policy_action, action)
    return -lmbda * jnp.mean(q_pi) + bc, lmbda, bc


@dataclasses.dataclass(frozen=True)
class TD3BC:
    """TD3 + behaviour cloning (sweepable: ``actor_lr``, ``critic_lr``, ``td3bc_alpha``,
    ``policy_noise``, ``noise_clip``)."""

    config: Config
    obs_dim: int
    act_dim: int
    stats: DataStats = DataStats()

    ALGOS: ClassVar[tuple[str, ...]] = ("td3_bc",)
    FINITE: ClassVar[tuple[str, ...]] = ("critic_loss", "q_abs_max", "actor_loss")

    __post_init__ = check_config
    act = deterministic_act  # evaluated as the others are; a key changes nothing

    @classmethod
    def sweepable(cls) -> tuple[str, ...]:
        own = tuple(f.name for f in dataclasses.fields(TD3BCHParams))
        return ("actor_lr", "critic_lr") + own

    @property
    def actor(self) -> DeterministicActor:
        return DeterministicActor(tuple(self.config.actor_hidden_dims), self.act_dim)

    @property
    def critic(self) -> EnsembleCritic:
        return EnsembleCritic(tuple(self.config.hidden_dims), self.config.num_members)

    def init(self, key: jax.Array, **hparams) -> TD3BCState:
        """A fresh state, targets equal to the online nets; any keyword of
        ``sweepable()`` may be a traced scalar."""
        return deterministic_init(self, key, hparams, TD3BCState, TD3BCHParams)

    # ------------------------------------------------------------ the steps
    def target(self, state: TD3BCState, batch: dict, key: jax.Array) -> jax.Array:
        """``y = r + gamma (1 - d) min_k Q_bar_k(s', a~)``, ``(B,)``."""
        hp, next_obs = state.hparams, batch["next_observations"]
        next_action = self.actor.apply(state.target_actor_params, next_obs)
        noise = jax.random.normal(key, next_action.shape, next_action.dtype)
        smoothed = smoothed_target_action(next_action, noise, hp.policy_noise, hp.noise_clip)
        next_q = q_heads(self.critic, state.target_critic_params, next_obs, smoothed)
        return batch["rewards"] + self.config.gamma * (1.0 - batch["terminals"]) * jnp.min(
            next_q, axis=0)

    def critic_step(self, state: TD3BCState, batch: dict, key: jax.Array
                    ) -> tuple[TD3BCState, Metrics]:
        """Every critic to the clipped double-Q target ``y`` (``L_Q``)."""
        return regress_critic(self, state, batch, self.target(state, batch, key))

    def actor_step(self, state: TD3BCState, batch: dict) -> tuple[TD3BCState, Metrics]:
        """The actor step on ``L_pi`` (its Q: ``Q_1`` alone), then Polyak of the target actor
        and critics (``deterministic_actor_step``)."""

        def q_1(critic_params, obs, pi):
            return q_heads(self.critic, critic_params, obs, pi)[0]

        return deterministic_actor_step(self, state, batch, q_1, actor_loss,
                                        state.hparams.td3bc_alpha,
                                        ("td3bc_lambda", "td3bc_bc_loss", "td3bc_q_pi"))

    # ----------------------------------------------------------------- update
    def update(self, state: TD3BCState, batch: dict) -> tuple[TD3BCState, Metrics]:
        """Critic step; actor + target step when ``(step + 1) % policy_freq == 0``
        (``lazy_update``: the counter runs first, as in the authors' code)."""
        return lazy_update(self, state, batch,
                           lambda step: (step + 1) % self.config.policy_freq == 0)

    # ----------------------------------------------------------- diagnostics
    def diagnostics(self, state: TD3BCState, batch: dict, key: jax.Array) -> Metrics:
        """The critics' disagreement at dataset and at policy actions and the policy action's
        distance from the data (``deterministic_diagnostics``; ``key`` unused)."""
        del key
        return deterministic_diagnostics(self, state, batch)
