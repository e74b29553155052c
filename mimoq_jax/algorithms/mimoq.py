"""MIMO-Q (Nguyen et al. 2024, §4) and SAC-N (An et al. 2021): one update, top to bottom.

K Q-heads -- MIMO-Q's one rank-one MIMO network, SAC-N's K separate networks
(``config.critic_of``) -- and a tanh-Gaussian actor pi. One update on a batch is

    critic:       y = r + gamma (1 - d) [min_k Qbar_k(s', a') - alpha log pi(a'|s')],
                  a' ~ pi(s')  (the entropy term per ``config.entropy_bonus``);
                  L_Q = sum_k mean_b (Q_k(s, a) - y)^2  (every head, the same target)
    actor:        L_pi = mean_b [alpha log pi(a~|s) - min_k Q_k(s, a~) - beta log pi(a|s)],
                  a~ ~ pi(s)  (beta = 0: SAC's actor, SAC-N's; ``bc_term="squashed_mean"``,
                  not the paper's: -||a - tanh(mean(s))||^2 / 2 in place of log pi(a|s))
    temperature:  L_alpha = -log alpha * mean_b [log pi(a~|s) + H_target],
                  H_target = -target_entropy_scale * |A|
    target:       Qbar <- tau Q + (1 - tau) Qbar  (Polyak)

the actor and temperature steps on every ``policy_freq``-th update, each step one Adam
step, in this order (critic -> actor -> temperature -> Polyak) for SAC-N and EDAC too,
where CORL's code steps temperature -> actor -> critic: here the actor sees the critic
this update trained, and both use the temperature of the step before. Member k of the
critic sees the whole batch (``batching="tile"``) or its own rows
``k B/K ... (k+1) B/K - 1`` (``"split"``); the target's min always needs every head at
``(s', a')``. The min in ``L_pi`` backpropagates through the arg-min head only
(``argmin_backward``: ``min_over_heads``), the same gradient as ``jnp.min`` at about one
member's backward cost.

EDAC, CQL and PBRL are this agent with another critic step (``Algorithm``; their files in
``mimoq_jax.algorithms``). A batch is a dict of ``observations (B, o)``, ``actions (B, a)``,
``rewards (B,)``, ``next_observations (B, o)``, ``terminals (B,)`` (1.0 = true terminal);
critic outputs are ``(K, N)``, member axis first. The agent never sees a seed axis;
``mimoq_jax.seeds`` adds it.

Sections: the state; the losses; the critic step; the agent (a fresh state, the actor +
temperature step, the update, acting, diagnostics).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, ClassVar

import flax.linen as nn
import flax.struct as struct
import jax
import jax.numpy as jnp
import optax

from mimoq_jax.algorithms.common import (Metrics, Params, Step, action_distance, adam,
                                         adam_step, apply_critic_grads, as_f32, check_algo,
                                         check_sweepable, critic_info, critic_loss,
                                         q_head_diagnostics, skip_branch, tanh_gaussian_action)
from mimoq_jax.config import Config, critic_of
from mimoq_jax.data.transforms import DataStats
from mimoq_jax.networks import (TanhGaussianActor, action_log_prob_parts, make_critic,
                                sample_action, split_members, tile_members)
from mimoq_jax.stats import royston_coefficient

CriticApply = Callable[..., jax.Array]

# The init keywords every SACAgent takes (``beta`` and ``target_entropy_scale`` go to
# ``hparams``; the learning rates live in the optimiser states).
BASE_SWEEPABLE: tuple[str, ...] = ("beta", "actor_lr", "critic_lr", "alpha_lr",
                                   "target_entropy_scale")


# ------------------------------------------------------------------ the state
@struct.dataclass
class HParams:
    """Hyper-parameters that are leaves of the state, so a vmap can sweep them. ``own``:
    the algorithm's own scalars (a ``flax.struct`` of ``Algorithm.hparams``; None for
    MIMO-Q and SAC-N)."""

    beta: jax.Array
    target_entropy: jax.Array
    own: Any = None


@struct.dataclass
class TrainState:
    """Everything one seed's run needs. ``step`` is an int32 scalar; under ``seeds`` it is
    shared (not vmapped) by all seeds, so the lazy actor ``lax.cond`` stays a real branch.
    ``own``: the algorithm's own state (``Algorithm.init_state``; None for most)."""

    actor_params: Params
    critic_params: Params
    target_critic_params: Params
    log_alpha: jax.Array
    actor_opt_state: optax.OptState
    critic_opt_state: optax.OptState
    alpha_opt_state: optax.OptState
    hparams: HParams
    key: jax.Array
    step: jax.Array
    own: Any = None


@dataclasses.dataclass(frozen=True)
class Algorithm:
    """One algorithm of the SAC family, as ``SACAgent`` runs it.

    ``algos``: the ``Config.algo`` names it serves. ``critic_step(agent, state, batch, key)
    -> (state, info)``: its critic update (``info`` holds ``critic_info``'s keys).
    ``hparams``: a ``flax.struct`` whose fields are Config names of its own sweepable
    scalars (``state.hparams.own``). ``init_state(agent)``: its own state (``state.own``).
    ``critic(config)``: its critic module when it is not ``critic_of(algo)``'s.
    """

    algos: tuple[str, ...]
    critic_step: Step
    hparams: type | None = None
    init_state: Callable[[Any], Any] | None = None
    critic: Callable[[Config], nn.Module] | None = None

    def sweepable(self) -> tuple[str, ...]:
        """Names ``init`` accepts as (traced) scalars: what a vmapped sweep may vary."""
        own = () if self.hparams is None else tuple(
            f.name for f in dataclasses.fields(self.hparams))
        return BASE_SWEEPABLE + own


# ------------------------------------------------------------------ the losses
def critic_target(reward: jax.Array, terminal: jax.Array, next_q_min: jax.Array,
                  next_log_prob: jax.Array, alpha: jax.Array, gamma: float,
                  entropy_bonus: bool = True) -> jax.Array:
    """``y = r + gamma (1 - done) [min_k Qbar_k(s', a') - alpha log pi(a'|s')]``, all ``(B,)``.

    ``terminal`` is the true terminal only (D4RL ``terminals``): a time-out still bootstraps.
    """
    soft_value = next_q_min - alpha * next_log_prob if entropy_bonus else next_q_min
    return reward + gamma * (1.0 - terminal) * soft_value


def actor_loss(alpha: jax.Array, log_prob_pi: jax.Array, q_min_pi: jax.Array,
               log_prob_data: jax.Array, beta: jax.Array) -> jax.Array:
    """``E[alpha log pi(a'|s) - min_k Q_k(s, a') - beta log pi(a|s)]``; inputs ``(B,)``."""
    return jnp.mean(alpha * log_prob_pi - q_min_pi - beta * log_prob_data)


def squashed_mean_log_prob(mean: jax.Array, action: jax.Array) -> jax.Array:
    """``log N(a; tanh(mean), I)`` up to its constant, ``-||a - tanh(mean)||^2 / 2``:
    ``(..., a) -> (...)``. The ``bc_term="squashed_mean"`` likelihood: no std, no inverse
    tanh, so an action at the bound weighs what any other does."""
    return -0.5 * jnp.sum((action - jnp.tanh(mean)) ** 2, axis=-1)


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


# ------------------------------------------------------------------ the critic step
def min_target(agent: SACAgent, state: TrainState, batch: dict, key: jax.Array
               ) -> jax.Array:
    """``y``, ``(B,)``: the min over the target critic's heads at ``(s', a')``, ``a'``
    drawn with ``key`` (its std scaled by ``target_action_std``, 1 unless probing)."""
    c, k = agent.config, agent.config.num_members
    mean, log_std = agent.actor.apply(state.actor_params, batch["next_observations"])
    next_act, next_log_prob = sample_action(key, mean, log_std, c.target_action_std)
    next_q = agent.critic.apply(state.target_critic_params,
                                tile_members(batch["next_observations"], k),
                                tile_members(next_act, k))  # (K, B)
    return critic_target(batch["rewards"], batch["terminals"], jnp.min(next_q, axis=0),
                         next_log_prob, jnp.exp(state.log_alpha), c.gamma, c.entropy_bonus)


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
        return critic_loss(q, y), q

    (loss, q), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.critic_params)
    return apply_critic_grads(agent, state, grads), critic_info(loss, q, target)


MIMOQ = Algorithm(algos=("mimoq", "sac_n"), critic_step=critic_step)


# ------------------------------------------------------------------ the agent
@dataclasses.dataclass(frozen=True)
class SACAgent:
    """Static part of the agent: config, shapes, the algorithm, the dataset's transforms
    (``mimoq_jax.data.transforms``: applied to every batch in ``update`` / ``diagnostics``
    and to observations in ``act``; none by default). Hashable."""

    config: Config
    obs_dim: int
    act_dim: int
    algorithm: Algorithm
    stats: DataStats = DataStats()

    # Metrics whose non-finite value marks a step as broken (``nonfinite`` counts those).
    FINITE: ClassVar[tuple[str, ...]] = ("critic_loss", "q_abs_max")

    def __post_init__(self):
        self.config.validate()
        check_algo(type(self).__name__, self.config, self.algorithm.algos)

    def sweepable(self) -> tuple[str, ...]:
        return self.algorithm.sweepable()

    @property
    def critic(self) -> nn.Module:
        c = self.config
        if self.algorithm.critic is not None:
            return self.algorithm.critic(c)
        return make_critic(critic_of(c.algo), c.hidden_dims, c.num_members,
                           c.critic_layer_norm)

    @property
    def actor(self) -> TanhGaussianActor:
        c = self.config
        return TanhGaussianActor(tuple(c.actor_hidden_dims), self.act_dim,
                                 c.log_std_min, c.log_std_max)

    # -------------------------------------------------------------- a fresh state
    def init(self, key: jax.Array, **hparams) -> TrainState:
        """A fresh state; every keyword (a name of ``sweepable()``) may be a traced scalar
        (that is how sweeps vmap)."""
        check_sweepable(type(self).__name__, hparams, self.sweepable())
        c, alg = self.config, self.algorithm
        pick = lambda name: as_f32(hparams.get(name), getattr(c, name))
        key, actor_key, critic_key = jax.random.split(key, 3)
        k = c.num_members
        obs = jnp.zeros((k, 1, self.obs_dim))
        critic_params = self.critic.init(critic_key, obs, jnp.zeros((k, 1, self.act_dim)))
        actor_params = self.actor.init(actor_key, obs[0])
        log_alpha = jnp.log(jnp.asarray(c.init_alpha, jnp.float32))
        own = None if alg.hparams is None else alg.hparams(
            **{f.name: pick(f.name) for f in dataclasses.fields(alg.hparams)})
        return TrainState(
            actor_params=actor_params,
            critic_params=critic_params,
            target_critic_params=critic_params,
            log_alpha=log_alpha,
            actor_opt_state=adam(pick("actor_lr")).init(actor_params),
            critic_opt_state=adam(pick("critic_lr")).init(critic_params),
            alpha_opt_state=adam(pick("alpha_lr")).init(log_alpha),
            hparams=HParams(beta=pick("beta"),
                            target_entropy=-pick("target_entropy_scale") * self.act_dim,
                            own=own),
            key=key,
            step=jnp.zeros((), jnp.int32),
            own=None if alg.init_state is None else alg.init_state(self),
        )

    # -------------------------------------------------------------- actor + temperature step
    def actor_step(self, state: TrainState, batch: dict, key: jax.Array
                   ) -> tuple[TrainState, Metrics]:
        """MIMO-Q's actor step, ``L_pi`` with ``a~ ~ pi(s)`` (beta = 0: SAC's), ``beta``
        times the batch's mean ``|min_k Q|`` with ``beta_q_scaled``, weighing
        ``squashed_mean_log_prob`` instead of ``log pi(a|s)`` with ``bc_term=
        "squashed_mean"`` (recorded as ``bc_term``); then SAC's temperature
        step ``L_alpha`` on the same samples, ``alpha`` clipped at ``alpha_max`` (> 0).
        The likelihood term is reported in its two parts (``networks.action_log_prob_parts``):
        only the Gaussian part has a gradient."""
        c = self.config
        alpha = jnp.exp(state.log_alpha)

        def loss_fn(actor_params):
            mean, log_std = self.actor.apply(actor_params, batch["observations"])
            act_pi, log_prob_pi = sample_action(key, mean, log_std)
            q_min, _ = min_over_heads(self.critic.apply, state.critic_params,
                                      batch["observations"], act_pi, c.num_members,
                                      c.argmin_backward)
            gauss, jacobian = action_log_prob_parts(mean, log_std, batch["actions"],
                                                    c.action_clip_eps)
            if c.bc_term == "squashed_mean":
                bc = squashed_mean_log_prob(mean, batch["actions"])
            else:
                bc = gauss + jacobian
            beta = state.hparams.beta
            if c.beta_q_scaled:
                beta = beta * jax.lax.stop_gradient(jnp.mean(jnp.abs(q_min)))
            loss = actor_loss(alpha, log_prob_pi, q_min, bc, beta)
            return loss, (log_prob_pi, gauss, jacobian, bc, q_min, beta)

        (loss, (log_prob_pi, gauss, jacobian, bc, q_min, beta)), grads = jax.value_and_grad(
            loss_fn, has_aux=True)(state.actor_params)
        actor_params, actor_opt_state = adam_step(adam(c.actor_lr), state.actor_params, grads,
                                                  state.actor_opt_state)
        alpha_loss, alpha_grad = jax.value_and_grad(temperature_loss)(
            state.log_alpha, log_prob_pi, state.hparams.target_entropy)
        log_alpha, alpha_opt_state = adam_step(adam(c.alpha_lr), state.log_alpha, alpha_grad,
                                               state.alpha_opt_state)
        if c.alpha_max > 0:
            log_alpha = jnp.minimum(log_alpha, jnp.log(c.alpha_max))
        info = {"actor_loss": loss, "alpha_loss": alpha_loss, "entropy": -jnp.mean(log_prob_pi),
                "log_likelihood_data": jnp.mean(gauss + jacobian),
                "log_likelihood_gauss": jnp.mean(gauss),
                "log_likelihood_jacobian": jnp.mean(jacobian), "bc_term": jnp.mean(bc),
                "q_pi_min": jnp.mean(q_min),
                "beta_effective": beta}
        state = state.replace(actor_params=actor_params, actor_opt_state=actor_opt_state,
                              log_alpha=log_alpha, alpha_opt_state=alpha_opt_state)
        return state, info

    # -------------------------------------------------------------- the update
    def update(self, state: TrainState, batch: dict) -> tuple[TrainState, Metrics]:
        """The algorithm's critic step; the actor + temperature step when ``step %
        policy_freq == 0``; Polyak."""
        batch = self.stats.transform_batch(batch)
        key, critic_key, actor_key = jax.random.split(state.key, 3)
        state, critic_metrics = self.algorithm.critic_step(self, state, batch, critic_key)
        do_policy = state.step % self.config.policy_freq == 0
        args = (state, batch, actor_key)
        skip = skip_branch(jax.eval_shape(self.actor_step, *args)[1])
        state, actor_metrics = jax.lax.cond(do_policy, self.actor_step, skip, *args)
        target = optax.incremental_update(state.critic_params, state.target_critic_params,
                                          self.config.tau)
        state = state.replace(target_critic_params=target, key=key, step=state.step + 1)
        return state, {**critic_metrics, **actor_metrics, "alpha": jnp.exp(state.log_alpha),
                       "policy_updated": do_policy.astype(jnp.float32)}

    # -------------------------------------------------------------- acting
    def act(self, actor_params: Params, obs: jax.Array, key: jax.Array | None = None
            ) -> jax.Array:
        """Deterministic ``tanh(mean)`` without a key; a sample from the policy with one."""
        mean, log_std = self.actor.apply(actor_params, self.stats.normalize_obs(obs))
        return tanh_gaussian_action(mean, log_std, key)

    # -------------------------------------------------------------- diagnostics
    def diagnostics(self, state: TrainState, batch: dict, key: jax.Array) -> Metrics:
        """How far the heads disagree, and where the policy has gone. All heads see the
        whole batch ``(B, ...)``; scalars, except ``q_pi_per_head (K,)``.

        ``q_*_spread`` is the std across heads (mean over rows), ``*_spread_rel`` the same
        divided by mean |Q| (the min of K heads sits ~Royston(K) of these below the mean, so
        a tiny relative spread is almost no penalty); ``action_distance`` is the mean L2
        distance of the deterministic policy action from the dataset action;
        ``fast_weight_spread`` the std across members of the rank-one fast weights
        relative to their mean magnitude (0 would mean identical members; MIMO only).
        ``pessimism`` is ``c_K * q_pi_spread``, about what the min over K heads takes off
        each backup (``c_K`` the Royston coefficient), and ``pessimism_ratio`` that over the
        batch's mean |reward|: above ~1 the min takes more than a step's reward off every
        backup, and Q falls through zero (BUILD_NOTES, "MIMO-Q on the mixed sets")."""
        batch = self.stats.transform_batch(batch)
        k = self.config.num_members
        obs = tile_members(batch["observations"], k)
        q_data = self.critic.apply(state.critic_params, obs,
                                   tile_members(batch["actions"], k))
        mean, log_std = self.actor.apply(state.actor_params, batch["observations"])
        act_pi, _ = sample_action(key, mean, log_std)
        q_pi = self.critic.apply(state.critic_params, obs, tile_members(act_pi, k))
        out = {**q_head_diagnostics(q_data, q_pi),
               "action_distance": action_distance(jnp.tanh(mean), batch["actions"]),
               "policy_std": jnp.mean(jnp.exp(log_std))}
        pessimism = royston_coefficient(k) * out["q_pi_spread"]
        out["pessimism"] = pessimism
        out["pessimism_ratio"] = pessimism / (jnp.abs(jnp.mean(batch["rewards"])) + 1e-8)
        spreads = [jnp.mean(jnp.std(w, axis=0)) / (jnp.mean(jnp.abs(w)) + 1e-8)
                   for path, w in jax.tree_util.tree_leaves_with_path(state.critic_params)
                   if jax.tree_util.keystr(path).endswith(("'fast_in']", "'fast_out']"))]
        if spreads:
            out["fast_weight_spread"] = jnp.mean(jnp.stack(spreads))
        return out
