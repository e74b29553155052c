"""The MIMO-Q agent: one train-state pytree and one pure, jit-able ``update``.

A batch is a dict of ``observations (B, o)``, ``actions (B, a)``, ``rewards (B,)``,
``next_observations (B, o)``, ``terminals (B,)`` (1.0 = true terminal). The agent never
sees a seed axis; ``mimoq_jax.seeds`` vmaps it.
"""

from __future__ import annotations

import dataclasses
import functools
import operator
from typing import Any, Callable

import flax.struct as struct
import jax
import jax.numpy as jnp
import optax

from mimoq_jax import losses
from mimoq_jax.config import Config
from mimoq_jax.data.replay import sample_batch
from mimoq_jax.data.transforms import DataStats
from mimoq_jax.networks import (TanhGaussianActor, action_log_prob, make_critic,
                                sample_action, split_members, tile_members)

Params = Any
Metrics = dict[str, jax.Array]

# Metrics produced by MIMO-Q's actor / temperature step (zeros on the steps that skip it) ...
MIMOQ_ACTOR_METRICS = ("actor_loss", "alpha_loss", "entropy", "log_likelihood_data",
                       "q_pi_min", "beta_effective")
# ... and by TD3-BC's delayed actor step (``mimoq_jax.algorithms.td3_bc``).
TD3BC_ACTOR_METRICS = ("actor_loss", "td3bc_lambda", "td3bc_bc_loss", "td3bc_q_pi")
# Every agent's actor-step metrics: each reducer (``reduce_metrics``, ``windows``)
# averages these only over the steps that ran the actor (``policy_updated``).
# An agent whose actor steps every update (BC, IQL) has ``policy_updated = 1`` throughout.
ACTOR_METRICS = tuple(dict.fromkeys(MIMOQ_ACTOR_METRICS + TD3BC_ACTOR_METRICS))
# Metrics whose non-finite value marks a step as broken (``nonfinite`` counts those steps).
FINITE_METRICS = ("critic_loss", "q_abs_max")


@struct.dataclass
class HParams:
    """Hyper-parameters that are leaves of the state, so a vmap can sweep them."""

    beta: jax.Array
    target_entropy: jax.Array


@struct.dataclass
class TrainState:
    """Everything one seed's run needs. ``step`` is an int32 scalar; under ``seeds`` it is
    shared (not vmapped) by all seeds, so the lazy actor ``lax.cond`` stays a real branch."""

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


def _adam(lr: float) -> optax.GradientTransformation:
    # The learning rate lives in the optimiser state, so it can be swept like any leaf.
    return optax.inject_hyperparams(optax.adam)(learning_rate=lr)


@dataclasses.dataclass(frozen=True)
class MIMOQ:
    """Static part of the agent: config, shapes, modules, optimisers. Hashable.

    ``stats``: the dataset's transforms (``mimoq_jax.data.transforms``), applied to every
    batch in ``update`` / ``diagnostics`` and to observations in ``act``; none by default."""

    config: Config
    obs_dim: int
    act_dim: int
    stats: DataStats = DataStats()

    def __post_init__(self):
        self.config.validate()

    @property
    def critic(self):
        c = self.config
        return make_critic(c.critic, c.hidden_dims, c.num_members)

    @property
    def actor(self) -> TanhGaussianActor:
        c = self.config
        return TanhGaussianActor(tuple(c.actor_hidden_dims), self.act_dim,
                                 c.log_std_min, c.log_std_max)

    # ------------------------------------------------------------------ init
    def init(self, key: jax.Array, beta=None, actor_lr=None, critic_lr=None, alpha_lr=None,
             target_entropy_scale=None) -> TrainState:
        """A fresh state. Any keyword may be a traced scalar (that is how sweeps vmap)."""
        c = self.config
        key, actor_key, critic_key = jax.random.split(key, 3)
        k = c.num_members
        obs = jnp.zeros((k, 1, self.obs_dim))
        act = jnp.zeros((k, 1, self.act_dim))
        critic_params = self.critic.init(critic_key, obs, act)
        actor_params = self.actor.init(actor_key, obs[0])
        log_alpha = jnp.log(jnp.asarray(c.init_alpha, jnp.float32))
        pick = lambda v, default: jnp.asarray(default if v is None else v, jnp.float32)
        scale = pick(target_entropy_scale, c.target_entropy_scale)
        return TrainState(
            actor_params=actor_params,
            critic_params=critic_params,
            target_critic_params=critic_params,
            log_alpha=log_alpha,
            actor_opt_state=_adam(pick(actor_lr, c.actor_lr)).init(actor_params),
            critic_opt_state=_adam(pick(critic_lr, c.critic_lr)).init(critic_params),
            alpha_opt_state=_adam(pick(alpha_lr, c.alpha_lr)).init(log_alpha),
            hparams=HParams(beta=pick(beta, c.beta), target_entropy=-scale * self.act_dim),
            key=key,
            step=jnp.zeros((), jnp.int32),
        )

    # ------------------------------------------------------------ the steps
    def min_head_target(self, state: TrainState, batch: dict, key: jax.Array) -> jax.Array:
        """``r + gamma (1 - d)(min_k Qbar_k(s', a') - alpha log pi(a'|s'))`` with
        ``a' ~ pi(s')`` (the entropy term per ``config.entropy_bonus``); ``(B,)``."""
        c, k = self.config, self.config.num_members
        mean, log_std = self.actor.apply(state.actor_params, batch["next_observations"])
        next_act, next_log_prob = sample_action(key, mean, log_std)
        next_q = self.critic.apply(state.target_critic_params,
                                   tile_members(batch["next_observations"], k),
                                   tile_members(next_act, k))  # (K, B)
        return losses.critic_target(batch["rewards"], batch["terminals"],
                                    jnp.min(next_q, axis=0), next_log_prob,
                                    jnp.exp(state.log_alpha), c.gamma, c.entropy_bonus)

    def _critic_step(self, state: TrainState, batch: dict, key: jax.Array
                     ) -> tuple[TrainState, Metrics]:
        c, k = self.config, self.config.num_members
        target = self.min_head_target(state, batch, key)
        members = tile_members if c.batching == "tile" else split_members
        obs, act = members(batch["observations"], k), members(batch["actions"], k)
        y = members(target, k)

        def loss_fn(critic_params):
            q = self.critic.apply(critic_params, obs, act)  # (K, N)
            return losses.critic_loss(q, y), q

        (loss, q), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.critic_params)
        updates, opt_state = _adam(c.critic_lr).update(grads, state.critic_opt_state)
        critic_params = optax.apply_updates(state.critic_params, updates)
        info = {"critic_loss": loss, "q_mean": jnp.mean(q), "q_abs_max": jnp.max(jnp.abs(q)),
                "target_mean": jnp.mean(target)}
        return state.replace(critic_params=critic_params, critic_opt_state=opt_state), info

    def _actor_step(self, state: TrainState, batch: dict, key: jax.Array
                    ) -> tuple[TrainState, Metrics]:
        c = self.config
        alpha = jnp.exp(state.log_alpha)

        def loss_fn(actor_params):
            mean, log_std = self.actor.apply(actor_params, batch["observations"])
            act_pi, log_prob_pi = sample_action(key, mean, log_std)
            q_min, _ = losses.min_over_heads(self.critic.apply, state.critic_params,
                                             batch["observations"], act_pi, c.num_members,
                                             c.argmin_backward)
            log_prob_data = action_log_prob(mean, log_std, batch["actions"], c.action_clip_eps)
            beta = state.hparams.beta
            if c.beta_q_scaled:
                beta = beta * jax.lax.stop_gradient(jnp.mean(jnp.abs(q_min)))
            loss = losses.actor_loss(alpha, log_prob_pi, q_min, log_prob_data, beta)
            return loss, (log_prob_pi, log_prob_data, q_min, beta)

        (loss, (log_prob_pi, log_prob_data, q_min, beta)), grads = jax.value_and_grad(
            loss_fn, has_aux=True)(state.actor_params)
        updates, actor_opt_state = _adam(c.actor_lr).update(grads, state.actor_opt_state)
        actor_params = optax.apply_updates(state.actor_params, updates)

        alpha_loss, alpha_grad = jax.value_and_grad(losses.temperature_loss)(
            state.log_alpha, log_prob_pi, state.hparams.target_entropy)
        alpha_updates, alpha_opt_state = _adam(c.alpha_lr).update(
            alpha_grad, state.alpha_opt_state)
        log_alpha = optax.apply_updates(state.log_alpha, alpha_updates)

        info = {"actor_loss": loss, "alpha_loss": alpha_loss, "entropy": -jnp.mean(log_prob_pi),
                "log_likelihood_data": jnp.mean(log_prob_data), "q_pi_min": jnp.mean(q_min),
                "beta_effective": beta}
        state = state.replace(actor_params=actor_params, actor_opt_state=actor_opt_state,
                              log_alpha=log_alpha, alpha_opt_state=alpha_opt_state)
        return state, info

    def _skip_actor_step(self, state: TrainState, batch: dict, key: jax.Array
                         ) -> tuple[TrainState, Metrics]:
        return state, {name: jnp.zeros((), jnp.float32) for name in MIMOQ_ACTOR_METRICS}

    # ----------------------------------------------------------------- update
    def update(self, state: TrainState, batch: dict) -> tuple[TrainState, Metrics]:
        """Critic step; actor + temperature step when ``step % policy_freq == 0``; Polyak."""
        batch = self.stats.transform_batch(batch)
        key, critic_key, actor_key = jax.random.split(state.key, 3)
        state, critic_info = self._critic_step(state, batch, critic_key)
        do_policy = state.step % self.config.policy_freq == 0
        state, actor_info = jax.lax.cond(do_policy, self._actor_step, self._skip_actor_step,
                                         state, batch, actor_key)
        target = optax.incremental_update(state.critic_params, state.target_critic_params,
                                          self.config.tau)
        state = state.replace(target_critic_params=target, key=key, step=state.step + 1)
        info = {**critic_info, **actor_info, "alpha": jnp.exp(state.log_alpha),
                "policy_updated": do_policy.astype(jnp.float32)}
        return state, info

    def update_n(self, state: TrainState, data: dict, num_steps: int
                 ) -> tuple[TrainState, Metrics]:
        """``num_steps`` updates in one ``lax.scan``, each on a batch sampled on device from
        ``data`` (a dict of device arrays with the batch keys). Metrics are averaged over
        the steps (actor metrics over the steps that ran the actor); ``q_abs_max`` is the max
        and ``nonfinite`` counts steps whose losses were not finite."""
        return scan_updates(self.update, state, data, num_steps, self.config.batch_size)

    # --------------------------------------------------------------- acting
    def act(self, actor_params: Params, obs: jax.Array, key: jax.Array | None = None
            ) -> jax.Array:
        """Deterministic ``tanh(mean)`` without a key; a sample from the policy with one."""
        mean, log_std = self.actor.apply(actor_params, self.stats.normalize_obs(obs))
        return tanh_gaussian_action(mean, log_std, key)

    def diagnostics(self, state: TrainState, batch: dict, key: jax.Array) -> Metrics:
        """How far the heads disagree, and where the policy has gone. All heads see the
        whole batch ``(B, ...)``; scalars, except ``q_pi_per_head (K,)``.

        ``q_*_spread`` is the std across heads (mean over rows), ``*_spread_rel`` the same
        divided by mean |Q| (the min of K heads sits ~Royston(K) of these below the mean, so
        a tiny relative spread is almost no penalty); ``action_distance`` is the mean L2
        distance of the deterministic policy action from the dataset action;
        ``fast_weight_spread`` the std across members of the rank-one fast weights
        relative to their mean magnitude (0 would mean identical members; MIMO only)."""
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
        spreads = [jnp.mean(jnp.std(w, axis=0)) / (jnp.mean(jnp.abs(w)) + 1e-8)
                   for path, w in jax.tree_util.tree_leaves_with_path(state.critic_params)
                   if jax.tree_util.keystr(path).endswith(("'fast_in']", "'fast_out']"))]
        if spreads:
            out["fast_weight_spread"] = jnp.mean(jnp.stack(spreads))
        return out


def tanh_gaussian_action(mean: jax.Array, log_std: jax.Array, key: jax.Array | None
                         ) -> jax.Array:
    """The action of a tanh-Gaussian policy ``(..., a)``: ``tanh(mean)`` without a key, a
    sample with one."""
    if key is None:
        return jnp.tanh(mean)
    return sample_action(key, mean, log_std)[0]


def q_head_diagnostics(q_data: jax.Array, q_pi: jax.Array) -> Metrics:
    """How far K Q-heads disagree at dataset actions, ``q_data (K, B)``, and at policy
    actions, ``q_pi (K, B)``: the std across heads (mean over rows), absolute and relative
    to mean |Q|, their gap, means, the max on the data, per-head Q at policy actions."""
    spread_data = jnp.mean(jnp.std(q_data, axis=0))
    spread_pi = jnp.mean(jnp.std(q_pi, axis=0))
    return {"q_data_mean": jnp.mean(q_data), "q_data_spread": spread_data,
            "q_pi_mean": jnp.mean(q_pi), "q_pi_spread": spread_pi,
            "ood_spread_gap": spread_pi - spread_data, "q_data_max": jnp.max(q_data),
            "q_data_spread_rel": spread_data / (jnp.mean(jnp.abs(q_data)) + 1e-8),
            "q_pi_spread_rel": spread_pi / (jnp.mean(jnp.abs(q_pi)) + 1e-8),
            "q_pi_per_head": jnp.mean(q_pi, axis=1)}


def action_distance(policy_actions: jax.Array, actions: jax.Array) -> jax.Array:
    """Mean L2 distance of the policy's actions ``(B, a)`` from the dataset's ``(B, a)``."""
    return jnp.mean(jnp.linalg.norm(policy_actions - actions, axis=-1))


def scan_updates(update: Callable[[Any, dict], tuple[Any, Metrics]], state: Any, data: dict,
                 num_steps: int, batch_size: int,
                 finite: tuple[str, ...] = FINITE_METRICS) -> tuple[Any, Metrics]:
    """``num_steps`` calls of ``update(state, batch)`` in one ``lax.scan``, each on a batch
    of ``batch_size`` rows sampled on device from ``data`` with a key split off
    ``state.key``; metrics reduced by ``reduce_metrics``. Any agent's ``update_n``."""

    def body(state, _):
        key, sample_key = jax.random.split(state.key)
        batch = sample_batch(sample_key, data, batch_size)
        return update(state.replace(key=key), batch)

    state, infos = jax.lax.scan(body, state, None, length=num_steps)
    return state, reduce_metrics(infos, finite)


def reduce_metrics(infos: Metrics, finite: tuple[str, ...] = FINITE_METRICS) -> Metrics:
    """Reduce metrics stacked ``(T, ...)`` by a scan to one value each (see ``update_n``):
    ``ACTOR_METRICS`` averaged over the steps with ``policy_updated``, ``q_abs_max`` as a
    max, the rest as a mean; ``nonfinite`` counts the steps where any of ``finite`` is not
    finite."""
    policy_steps = jnp.maximum(jnp.sum(infos["policy_updated"]), 1.0)
    out = {}
    for name, values in infos.items():
        if name in ACTOR_METRICS:
            out[name] = jnp.sum(values * infos["policy_updated"]) / policy_steps
        elif name == "q_abs_max":
            out[name] = jnp.max(values)
        else:
            out[name] = jnp.mean(values)
    broken = functools.reduce(operator.or_, [~jnp.isfinite(infos[name]) for name in finite])
    out["nonfinite"] = jnp.sum(broken).astype(jnp.float32)
    return out
