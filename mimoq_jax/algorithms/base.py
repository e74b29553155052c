"""What every algorithm plug-in shares: the MIMO-Q agent's shape, more hparams leaves, and the
pieces of an ensemble critic step.

An algorithm is a subclass of ``mimoq_jax.agent.MIMOQ`` that overrides ``_critic_step``
(and, where it must, ``_actor_step`` or ``critic``), so ``update``, ``update_n``, ``act``,
``diagnostics``, the lazy actor ``lax.cond`` and the Polyak step are MIMO-Q's own. Its
sweepable scalars are Config field names listed in ``SWEEPABLE``; ``init(key, name=value)``
puts each into the state's ``hparams`` leaf, so ``seeds.init_seeds`` vmaps them like ``beta``.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import optax

from mimoq_jax.agent import MIMOQ, Metrics, TrainState
from mimoq_jax.networks import sample_action

# The init keywords MIMOQ itself takes (``beta`` and ``target_entropy_scale`` go to
# ``hparams``; the learning rates live in the optimiser states).
BASE_SWEEPABLE: tuple[str, ...] = ("beta", "actor_lr", "critic_lr", "alpha_lr",
                                   "target_entropy_scale")


def adam(lr) -> optax.GradientTransformation:
    """The same optimiser as the agent's: the learning rate is a leaf of its state (so
    ``update`` reads the swept value from the state, not this ``lr``)."""
    return optax.inject_hyperparams(optax.adam)(learning_rate=lr)


def as_f32(value, default) -> jax.Array:
    return jnp.asarray(default if value is None else value, jnp.float32)


def check_algo(agent_name: str, config, algos: tuple[str, ...]) -> None:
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


@dataclasses.dataclass(frozen=True)
class PluginAgent(MIMOQ):
    """MIMO-Q's agent with the algorithm's own scalars as ``hparams`` leaves.

    Subclasses set ``ALGOS`` (the ``Config.algo`` values they serve), ``OWN_HPARAMS`` (Config
    fields that become leaves of ``HPARAMS``, a ``flax.struct`` dataclass that also holds
    ``beta`` and ``target_entropy``, which MIMO-Q's actor step reads) and may extend the
    state in ``_extend_state``.
    """

    ALGOS: ClassVar[tuple[str, ...]] = ("mimoq", "sac_n")
    OWN_HPARAMS: ClassVar[tuple[str, ...]] = ()
    HPARAMS: ClassVar[type | None] = None

    @classmethod
    def sweepable(cls) -> tuple[str, ...]:
        """Names ``init`` accepts as (traced) scalars: what a vmapped sweep may vary."""
        return BASE_SWEEPABLE + cls.OWN_HPARAMS

    def __post_init__(self):
        super().__post_init__()
        check_algo(type(self).__name__, self.config, self.ALGOS)

    def init(self, key: jax.Array, **hparams) -> TrainState:
        """A fresh state; every keyword (a name of ``sweepable()``) may be a traced scalar."""
        check_sweepable(type(self).__name__, hparams, self.sweepable())
        state = super().init(key, **{k: v for k, v in hparams.items() if k in BASE_SWEEPABLE})
        if self.HPARAMS is not None:
            own = {name: as_f32(hparams.get(name), getattr(self.config, name))
                   for name in self.OWN_HPARAMS}
            state = state.replace(hparams=self.HPARAMS(
                beta=state.hparams.beta, target_entropy=state.hparams.target_entropy, **own))
        return self._extend_state(state)

    def _extend_state(self, state: TrainState) -> TrainState:
        return state


def extend(state: TrainState, cls: type, **extra) -> TrainState:
    """``state`` as an instance of the ``TrainState`` subclass ``cls`` with ``extra`` fields."""
    return cls(**{f.name: getattr(state, f.name) for f in dataclasses.fields(state)}, **extra)


def apply_critic_grads(agent: MIMOQ, state: TrainState, grads) -> TrainState:
    """One Adam step of the critic (its learning rate is read from its optimiser state)."""
    updates, opt_state = adam(agent.config.critic_lr).update(grads, state.critic_opt_state)
    return state.replace(critic_params=optax.apply_updates(state.critic_params, updates),
                         critic_opt_state=opt_state)


def critic_info(loss: jax.Array, q: jax.Array, target: jax.Array) -> Metrics:
    """The critic metrics every algorithm reports (the records and plots read these)."""
    return {"critic_loss": loss, "q_mean": jnp.mean(q), "q_abs_max": jnp.max(jnp.abs(q)),
            "target_mean": jnp.mean(target)}


def repeat_policy_actions(agent: MIMOQ, actor_params, obs: jax.Array, num: int,
                          key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``num`` samples of ``pi(.|s)`` per row: ``obs (B, o)`` -> ``actions (num, B, a)``,
    ``log_probs (num, B)``, without gradients (they are fixed inputs of a critic loss)."""
    mean, log_std = agent.actor.apply(actor_params, obs)
    shape = (num,) + mean.shape
    act, log_prob = sample_action(key, jnp.broadcast_to(mean, shape),
                                  jnp.broadcast_to(log_std, shape))
    return jax.lax.stop_gradient(act), jax.lax.stop_gradient(log_prob)


@dataclasses.dataclass(frozen=True)
class MIMOQAgent(PluginAgent):
    """MIMO-Q (``algo="mimoq"``) and SAC-N (``algo="sac_n"``): today's agent unchanged, with
    the plug-in interface (``sweepable``, ``ALGOS``)."""
