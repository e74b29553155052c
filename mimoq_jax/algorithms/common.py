"""What every agent of ``mimoq_jax.algorithms`` is made of: Adam steps, critic regression and
its metrics, the skip branch of a lazy step, the policy helpers, the diagnostics, and the
deterministic-actor machinery TD3-BC and ReBRAC share (the actor-and-targets step, the lazy
update, their diagnostics).

Every agent is a frozen dataclass of ``config``, shapes and the dataset's ``DataStats`` with
one protocol -- ``init(key, **sweepable)``, a pure ``update(state, batch)``,
``act(actor_params, obs, key=None)``, ``diagnostics`` and a ``flax.struct`` state with
``actor_params``, ``key``, a shared int32 ``step`` and an ``hparams`` leaf -- built from
these functions. Nothing here is SAC's: BC, TD3-BC, ReBRAC and IQL import this file and
not ``mimoq``.

Shapes: ``B`` batch rows, ``K`` members; critic outputs are ``(K, N)`` (member axis first).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from mimoq_jax.config import Config
from mimoq_jax.networks import sample_action, tile_members

Params = Any
Metrics = dict[str, jax.Array]
Step = Callable[..., tuple[Any, Metrics]]


# ------------------------------------------------------------------ optimiser
def adam(lr) -> optax.GradientTransformation:
    """Every agent's optimiser. The learning rate lives in the optimiser state (so it can be
    swept like any leaf); ``update`` reads it from there, not from this ``lr``."""
    return optax.inject_hyperparams(optax.adam)(learning_rate=lr)


def adam_step(opt: optax.GradientTransformation, params: Params, grads: Params,
              opt_state: optax.OptState) -> tuple[Params, optax.OptState]:
    """One optimiser step: ``(new params, new optimiser state)``."""
    updates, opt_state = opt.update(grads, opt_state)
    return optax.apply_updates(params, updates), opt_state


def apply_critic_grads(agent: Any, state: Any, grads: Params) -> Any:
    """One Adam step of ``state.critic_params`` (its learning rate read from its optimiser
    state)."""
    params, opt_state = adam_step(adam(agent.config.critic_lr), state.critic_params, grads,
                                  state.critic_opt_state)
    return state.replace(critic_params=params, critic_opt_state=opt_state)


# ------------------------------------------------------------------ critic regression
def critic_loss(q: jax.Array, target: jax.Array) -> jax.Array:
    """Every member regresses to the same target: sum over members of each member's MSE.

    ``q, target: (K, N)``. Summing (as CORL's SAC-N / EDAC do) gives each member the
    gradient it would get if trained alone.
    """
    return jnp.sum(jnp.mean((q - target) ** 2, axis=1))


def critic_info(loss: jax.Array, q: jax.Array, target: jax.Array) -> Metrics:
    """The critic metrics every agent with a critic reports (records and plots read these)."""
    return {"critic_loss": loss, "q_mean": jnp.mean(q), "q_abs_max": jnp.max(jnp.abs(q)),
            "target_mean": jnp.mean(target)}


# ------------------------------------------------------------------ a lazy step's skip branch
def skip_branch(metric_shapes: Any) -> Step:
    """The other branch of a ``lax.cond`` on a step ``(state, *args) -> (state, metrics)``:
    the state unchanged and zeros shaped like ``metric_shapes``, the step's metrics as
    ``jax.eval_shape(step, state, *args)[1]`` gives them (every reducer leaves such steps
    out of the actor metrics' means). The caller takes the shapes, so a step's trace never
    comes back here and then into the step's own file."""

    def skip(state, *args):
        return state, jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), metric_shapes)

    return skip


# ------------------------------------------------------------------ config and hyper-parameters
def as_f32(value, default) -> jax.Array:
    """``value`` (possibly traced) as a float32 scalar, ``default`` when it is None."""
    return jnp.asarray(default if value is None else value, jnp.float32)


def check_algo(agent_name: str, config: Config, algos: tuple[str, ...]) -> None:
    """Refuse a config whose ``algo`` this agent does not run."""
    if config.algo not in algos:
        raise ValueError(f"{agent_name} runs algo {'/'.join(algos)}, "
                         f"got config.algo={config.algo!r}")


def check_sweepable(agent_name: str, hparams: dict, sweepable: tuple[str, ...]) -> None:
    """Refuse an ``init`` keyword that is not one of the agent's ``sweepable()`` names."""
    unknown = sorted(set(hparams) - set(sweepable))
    if unknown:
        raise TypeError(f"{agent_name}.init: {', '.join(unknown)} cannot be swept; "
                        f"sweepable: {', '.join(sweepable)}")


def check_config(agent: Any) -> None:
    """A baseline's ``__post_init__``: its config valid and one of its ``ALGOS``."""
    agent.config.validate()
    check_algo(type(agent).__name__, agent.config, agent.ALGOS)


def pick(hparams: dict, config: Config, name: str) -> jax.Array:
    """``hparams[name]`` (possibly traced) when given, else the ``Config`` field ``name``."""
    return as_f32(hparams.get(name), getattr(config, name))


def hparams_leaf(cls: type, config: Config, hparams: dict) -> Any:
    """The ``flax.struct`` hparams ``cls`` of a fresh state, each field ``pick``ed."""
    return cls(**{f.name: pick(hparams, config, f.name) for f in dataclasses.fields(cls)})


# ------------------------------------------------------------------ critics
def q_heads(critic: nn.Module, params: Params, obs: jax.Array, act: jax.Array) -> jax.Array:
    """Every head of a K-member critic on the same rows: ``obs (B, o)``, ``act (B, a)`` ->
    ``(K, B)``."""
    k = critic.num_members
    return critic.apply(params, tile_members(obs, k), tile_members(act, k))


def regress_critic(agent: Any, state: Any, batch: dict, target: jax.Array
                   ) -> tuple[Any, Metrics]:
    """One Adam step of every head of ``agent.critic`` towards ``target (B,)``:
    ``sum_k mean_b (Q_k(s, a) - y)^2`` (``critic_loss``); ``state`` holds
    ``critic_params`` and ``critic_opt_state``. Returns the critic metrics too."""

    def loss_fn(critic_params):
        q = q_heads(agent.critic, critic_params, batch["observations"], batch["actions"])
        return critic_loss(q, jnp.broadcast_to(target, q.shape)), q

    (loss, q), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.critic_params)
    return apply_critic_grads(agent, state, grads), critic_info(loss, q, target)


def init_critic(critic: nn.Module, key: jax.Array, obs_dim: int, act_dim: int) -> Params:
    """Parameters of a K-member critic for ``(obs_dim,)`` observations, ``(act_dim,)``
    actions."""
    k = critic.num_members
    return critic.init(key, jnp.zeros((k, 1, obs_dim)), jnp.zeros((k, 1, act_dim)))


# ------------------------------------------------------------------ policies
def tanh_gaussian_action(mean: jax.Array, log_std: jax.Array, key: jax.Array | None
                         ) -> jax.Array:
    """The action of a tanh-Gaussian policy ``(..., a)``: ``tanh(mean)`` without a key, a
    sample with one."""
    if key is None:
        return jnp.tanh(mean)
    return sample_action(key, mean, log_std)[0]


def repeat_policy_actions(agent: Any, actor_params: Params, obs: jax.Array, num: int,
                          key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``num`` samples of ``agent``'s tanh-Gaussian ``pi(.|s)`` per row: ``obs (B, o)`` ->
    ``actions (num, B, a)``, ``log_probs (num, B)``, without gradients (they are fixed inputs
    of a critic loss: CQL's, PBRL's)."""
    mean, log_std = agent.actor.apply(actor_params, obs)
    shape = (num,) + mean.shape
    act, log_prob = sample_action(key, jnp.broadcast_to(mean, shape),
                                  jnp.broadcast_to(log_std, shape))
    return jax.lax.stop_gradient(act), jax.lax.stop_gradient(log_prob)


def deterministic_act(agent: Any, actor_params: Params, obs: jax.Array,
                      key: jax.Array | None = None) -> jax.Array:
    """``act`` of an agent with a deterministic actor: ``pi(s)`` of raw observations
    ``(..., o)`` (normalised by the agent's ``stats`` first). A key is accepted (the agents'
    protocol) and changes nothing."""
    del key
    return agent.actor.apply(actor_params, agent.stats.normalize_obs(obs))


def behaviour_mse(policy_action: jax.Array, action: jax.Array) -> jax.Array:
    """``mean_(b,j) (pi(s_b)_j - a_bj)^2`` over ``(B, a)``: the element mean, as PyTorch's
    ``F.mse_loss`` (BC's loss, TD3-BC's BC term)."""
    return jnp.mean((policy_action - action) ** 2)


# ------------------------------------------------------------------ diagnostics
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


# ------------------------------------------------------------------ deterministic actors
# TD3-BC and ReBRAC: a critic step every update, and on the updates a policy schedule picks
# one Adam step of a deterministic actor pi(s) followed by Polyak of the target actor and
# critics. Each agent's file keeps its own losses, target, Q and schedule.
def deterministic_init(agent: Any, key: jax.Array, hparams: dict, state_cls: type,
                       hparams_cls: type) -> Any:
    """A fresh ``state_cls`` of an agent with a deterministic actor and its critics, the
    targets equal to the online nets; any keyword of ``agent.sweepable()`` in ``hparams``
    may be a traced scalar (``hparams_cls`` holds the agent's own)."""
    check_sweepable(type(agent).__name__, hparams, agent.sweepable())
    actor_lr, critic_lr = (pick(hparams, agent.config, n) for n in ("actor_lr", "critic_lr"))
    key, actor_key, critic_key = jax.random.split(key, 3)
    actor_params = agent.actor.init(actor_key, jnp.zeros((1, agent.obs_dim)))
    critic_params = init_critic(agent.critic, critic_key, agent.obs_dim, agent.act_dim)
    return state_cls(
        actor_params=actor_params, target_actor_params=actor_params,
        critic_params=critic_params, target_critic_params=critic_params,
        actor_opt_state=adam(actor_lr).init(actor_params),
        critic_opt_state=adam(critic_lr).init(critic_params),
        hparams=hparams_leaf(hparams_cls, agent.config, hparams), key=key,
        step=jnp.zeros((), jnp.int32))


def deterministic_actor_step(agent: Any, state: Any, batch: dict,
                             q_used: Callable[[Params, jax.Array, jax.Array], jax.Array],
                             actor_loss: Callable[..., tuple[jax.Array, jax.Array, jax.Array]],
                             weight: jax.Array, names: tuple[str, str, str]
                             ) -> tuple[Any, Metrics]:
    """One Adam step of ``agent.actor`` (learning rate read from its optimiser state) on
    ``actor_loss(q_used(critic_params, s, pi(s)), pi(s), a, weight)``, then
    ``theta_bar <- tau theta + (1 - tau) theta_bar`` for the target actor (from the actor
    just stepped) and the target critics.

    ``q_used``: the Q the actor maximises, ``(critic params, obs (B, o), pi (B, a)) -> (B,)``
    (TD3-BC: ``Q_1``; ReBRAC: the min over the critics); ``actor_loss``:
    ``(q_pi, pi, a, weight) -> (loss, lambda, BC term)``; ``weight``: that loss's
    hyper-parameter (TD3-BC's alpha, ReBRAC's beta_1). ``state`` holds ``actor_params``,
    ``actor_opt_state``, ``critic_params`` and both targets. Metrics: ``actor_loss`` and,
    under ``names``, lambda, the BC term and the mean of ``q_pi``.
    """
    c, obs = agent.config, batch["observations"]

    def loss_fn(actor_params):
        pi = agent.actor.apply(actor_params, obs)
        q_pi = q_used(state.critic_params, obs, pi)
        loss, lmbda, bc = actor_loss(q_pi, pi, batch["actions"], weight)
        return loss, (lmbda, bc, q_pi)

    (loss, (lmbda, bc, q_pi)), grads = jax.value_and_grad(loss_fn, has_aux=True)(
        state.actor_params)
    params, opt_state = adam_step(adam(c.actor_lr), state.actor_params, grads,
                                  state.actor_opt_state)
    state = state.replace(
        actor_params=params, actor_opt_state=opt_state,
        target_actor_params=optax.incremental_update(params, state.target_actor_params,
                                                     c.tau),
        target_critic_params=optax.incremental_update(
            state.critic_params, state.target_critic_params, c.tau))
    lambda_name, bc_name, q_name = names
    return state, {"actor_loss": loss, lambda_name: lmbda, bc_name: bc,
                   q_name: jnp.mean(q_pi)}


def lazy_update(agent: Any, state: Any, batch: dict,
                policy_due: Callable[[jax.Array], jax.Array]) -> tuple[Any, Metrics]:
    """``update`` of an agent whose actor (and targets) step only on some updates: the batch
    through ``agent.stats``; ``agent.critic_step(state, batch, key)`` with a key split off
    ``state.key``; ``agent.actor_step(state, batch)`` on the new critic when
    ``policy_due(state.step)`` (the update's step, before it is incremented), else the state
    unchanged and zero actor metrics (``skip_branch``); then the key moves on and ``step``
    by one. Metrics: the critic's, the actor's and ``policy_updated`` (1.0 or 0.0)."""
    batch = agent.stats.transform_batch(batch)
    key, noise_key = jax.random.split(state.key)
    state, info = agent.critic_step(state, batch, noise_key)
    do_policy = policy_due(state.step)
    skip = skip_branch(jax.eval_shape(agent.actor_step, state, batch)[1])
    state, actor_info = jax.lax.cond(do_policy, agent.actor_step, skip, state, batch)
    state = state.replace(key=key, step=state.step + 1)
    return state, {**info, **actor_info, "policy_updated": do_policy.astype(jnp.float32)}


def deterministic_diagnostics(agent: Any, state: Any, batch: dict) -> Metrics:
    """``diagnostics`` of an agent with a deterministic actor and K critics, on a raw batch
    (through ``agent.stats`` first): the critics' disagreement at dataset and at policy
    actions (``q_head_diagnostics``) and the policy action's distance from the data."""
    batch = agent.stats.transform_batch(batch)
    obs = batch["observations"]
    pi = agent.actor.apply(state.actor_params, obs)
    q_data = q_heads(agent.critic, state.critic_params, obs, batch["actions"])
    q_pi = q_heads(agent.critic, state.critic_params, obs, pi)
    return {**q_head_diagnostics(q_data, q_pi),
            "action_distance": action_distance(pi, batch["actions"])}
