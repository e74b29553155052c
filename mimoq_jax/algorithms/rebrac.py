"""ReBRAC (Tarasov et al. 2023, "Revisiting the Minimalist Approach to Offline Reinforcement
Learning").

TD3+BC with the design choices of later methods put back in: a behaviour-cloning penalty in
the critic's target as well as in the actor, LayerNorm in the critic, deeper nets (3 x 256),
a larger batch (1024) and learning rate (1e-3). Every step, each of the K (= 2) critics
regresses to a target that charges the smoothed target action for its distance from the
action the data took at ``s'``:

    a' = clip(pi_bar(s') + clip(eps, -c, c), -1, 1),    eps ~ N(0, sigma^2)
    y  = r + gamma (1 - d) [ min_k Q_bar_k(s', a') - beta_2 ||a' - a_next||^2 ]
    L_Q(theta) = sum_k E_(s,a)~D [ (Q_k(s, a) - y)^2 ]

(``a_next``: the batch's ``next_actions``, made from the transitions by
``mimoq_jax.data.replay.next_actions``), and every ``policy_freq`` (= 2) steps the
deterministic actor takes one step on

    q(s) = min_k Q_k(s, pi(s)),    lambda = 1 / E_s |q(s)|     (no gradient through lambda)
    L_pi(phi) = E_(s,a)~D [ beta_1 ||pi(s) - a||^2 - lambda q(s) ]

after which the target actor and target critics move by Polyak averaging,
``theta_bar <- tau theta + (1 - tau) theta_bar``. ``||.||^2`` is summed over the action
dimensions (TD3-BC's BC term is their mean). ``beta_1 = rebrac_actor_bc``,
``beta_2 = rebrac_critic_bc`` (per dataset: ``config.PRESETS["rebrac"]``),
``sigma = policy_noise`` (0.2), ``c = noise_clip`` (0.5), ``tau`` (5e-3). The critic has a
LayerNorm after every hidden ReLU; the actor has none (CORL's D4RL locomotion configs).

What differs from TD3-BC here, besides the two penalties: the actor maximises the min of
the critics (TD3-BC: ``Q_1``), its Q term is weighted by ``1 / mean|q|`` alone (TD3-BC:
``alpha / mean|Q_1|``), and, as in CORL's ``rebrac.py``, the actor runs on the first update
and every ``policy_freq``-th after it (``step % policy_freq == 0``; TD3-BC's counter runs
first, so its first actor step is update ``policy_freq``). The actor step sees the critic
this update just trained. Deviations from CORL: BUILD_NOTES' table.

Sources: corl-team/CORL ``algorithms/offline/rebrac.py`` @eeeeef2 and its
``configs/offline/rebrac``; the authors' tinkoff-ai/ReBRAC (paper: arXiv 2305.09836).
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import flax.struct as struct
import jax
import jax.numpy as jnp
import optax

from mimoq_jax.algorithms.common import (Metrics, Params, check_config, deterministic_act,
                                         deterministic_actor_step, deterministic_diagnostics,
                                         deterministic_init, lazy_update, q_heads,
                                         regress_critic)
from mimoq_jax.algorithms.td3_bc import smoothed_target_action
from mimoq_jax.config import Config
from mimoq_jax.data.replay import BATCH_KEYS, NEXT_ACTIONS
from mimoq_jax.data.transforms import DataStats
from mimoq_jax.networks import DeterministicActor, EnsembleCritic


@struct.dataclass
class ReBRACHParams:
    rebrac_actor_bc: jax.Array  # beta_1
    rebrac_critic_bc: jax.Array  # beta_2
    policy_noise: jax.Array
    noise_clip: jax.Array


@struct.dataclass
class ReBRACState:
    actor_params: Params
    target_actor_params: Params
    critic_params: Params
    target_critic_params: Params
    actor_opt_state: optax.OptState
    critic_opt_state: optax.OptState
    hparams: ReBRACHParams
    key: jax.Array
    step: jax.Array  # int32 scalar, shared by all seeds


def squared_distance(x: jax.Array, y: jax.Array) -> jax.Array:
    """``||x - y||^2`` summed over the action dimensions: ``(B, a), (B, a) -> (B,)``."""
    return jnp.sum((x - y) ** 2, axis=-1)


def actor_loss(q_pi: jax.Array, policy_action: jax.Array, action: jax.Array,
               beta: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """``mean(beta ||pi - a||^2 - lambda q_pi)`` with ``lambda = 1 / mean|q_pi|`` held
    constant; ``q_pi (B,)`` (the min over critics), actions ``(B, a)`` ->
    ``(loss, lambda, mean ||pi - a||^2)``."""
    lmbda = 1.0 / jax.lax.stop_gradient(jnp.mean(jnp.abs(q_pi)))
    bc = squared_distance(policy_action, action)
    return jnp.mean(beta * bc - lmbda * q_pi), lmbda, jnp.mean(bc)


@dataclasses.dataclass(frozen=True)
class ReBRAC:
    """TD3-BC with BC penalties in the actor and the critic's target, LayerNorm critics
    (sweepable: ``actor_lr``, ``critic_lr``, ``rebrac_actor_bc``, ``rebrac_critic_bc``,
    ``policy_noise``, ``noise_clip``). Its batches carry ``next_actions`` too."""

    config: Config
    obs_dim: int
    act_dim: int
    stats: DataStats = DataStats()

    ALGOS: ClassVar[tuple[str, ...]] = ("rebrac",)
    FINITE: ClassVar[tuple[str, ...]] = ("critic_loss", "q_abs_max", "actor_loss")
    BATCH_KEYS: ClassVar[tuple[str, ...]] = BATCH_KEYS + (NEXT_ACTIONS,)

    __post_init__ = check_config
    act = deterministic_act  # evaluated as the others are; a key changes nothing

    @classmethod
    def sweepable(cls) -> tuple[str, ...]:
        own = tuple(f.name for f in dataclasses.fields(ReBRACHParams))
        return ("actor_lr", "critic_lr") + own

    @property
    def actor(self) -> DeterministicActor:
        return DeterministicActor(tuple(self.config.actor_hidden_dims), self.act_dim)

    @property
    def critic(self) -> EnsembleCritic:
        return EnsembleCritic(tuple(self.config.hidden_dims), self.config.num_members,
                              layer_norm=True)

    def init(self, key: jax.Array, **hparams) -> ReBRACState:
        """A fresh state, targets equal to the online nets; any keyword of
        ``sweepable()`` may be a traced scalar."""
        return deterministic_init(self, key, hparams, ReBRACState, ReBRACHParams)

    # ------------------------------------------------------------ the steps
    def target(self, state: ReBRACState, batch: dict, key: jax.Array
               ) -> tuple[jax.Array, jax.Array]:
        """``y (B,)`` and the penalised distance ``||a' - a_next||^2 (B,)``."""
        hp, next_obs = state.hparams, batch["next_observations"]
        next_action = self.actor.apply(state.target_actor_params, next_obs)
        noise = jax.random.normal(key, next_action.shape, next_action.dtype)
        smoothed = smoothed_target_action(next_action, noise, hp.policy_noise, hp.noise_clip)
        distance = squared_distance(smoothed, batch[NEXT_ACTIONS])
        next_q = jnp.min(q_heads(self.critic, state.target_critic_params, next_obs, smoothed),
                         axis=0)
        y = batch["rewards"] + self.config.gamma * (1.0 - batch["terminals"]) * (
            next_q - hp.rebrac_critic_bc * distance)
        return y, distance

    def critic_step(self, state: ReBRACState, batch: dict, key: jax.Array
                    ) -> tuple[ReBRACState, Metrics]:
        """Every critic to the penalised target ``y`` (``L_Q``)."""
        y, distance = self.target(state, batch, key)
        state, info = regress_critic(self, state, batch, y)
        return state, {**info, "rebrac_next_bc": jnp.mean(distance)}

    def actor_step(self, state: ReBRACState, batch: dict) -> tuple[ReBRACState, Metrics]:
        """The actor step on ``L_pi`` (its Q: the min over the critics), then Polyak of the
        target actor and critics (``deterministic_actor_step``)."""

        def q_min(critic_params, obs, pi):
            return jnp.min(q_heads(self.critic, critic_params, obs, pi), axis=0)

        return deterministic_actor_step(self, state, batch, q_min, actor_loss,
                                        state.hparams.rebrac_actor_bc,
                                        ("rebrac_lambda", "rebrac_bc", "rebrac_q_pi"))

    # ----------------------------------------------------------------- update
    def update(self, state: ReBRACState, batch: dict) -> tuple[ReBRACState, Metrics]:
        """Critic step; actor + target step when ``step % policy_freq == 0``, the first
        update included (``lazy_update``, as CORL's ``rebrac.py``)."""
        return lazy_update(self, state, batch,
                           lambda step: step % self.config.policy_freq == 0)

    # ----------------------------------------------------------- diagnostics
    def diagnostics(self, state: ReBRACState, batch: dict, key: jax.Array) -> Metrics:
        """The critics' disagreement at dataset and at policy actions and the policy action's
        distance from the data (``deterministic_diagnostics``; ``key`` unused)."""
        del key
        return deterministic_diagnostics(self, state, batch)
