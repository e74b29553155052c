"""Batched, lockstep MuJoCo evaluation.

Training evaluates every ensemble/seed member on several episodes. Calling a
jitted actor once per (seed, episode, step) would be dominated by dispatch
overhead, so all S*E environments advance in lockstep and a single batched
policy call per step produces the actions for all of them.

Shapes used throughout: S = number of seeds (independent agents), E = episodes
per seed, obs_dim / act_dim = flat observation / action sizes.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import numpy as np

from mimoq_jax.data.eval_env import EvalEnv, as_eval_env
from mimoq_jax.stats import finite_mean_std
from mimoq_jax.stepper import BatchedEnvs

__all__ = ["EvalResult", "Evaluator", "evaluate", "return_statistics", "episode_seed"]

# Seeds are derived as seed * EVAL_RUN_SEED_STRIDE + s * _SEED_STRIDE + e. The run stride
# is a prime so consecutive evaluation seeds don't hit easily-aligned offsets;
# uniqueness within one run only needs e < _SEED_STRIDE.
EVAL_RUN_SEED_STRIDE = 100_003
_SEED_STRIDE = 1000


@dataclasses.dataclass(frozen=True)
class EvalResult:
    """Outcome of one batched evaluation.

    Attributes:
      returns: (S, E) float64 undiscounted episode returns. A whole seed row is
        NaN if the seed was inactive or its policy emitted non-finite actions.
      lengths: (S, E) int64 number of env steps taken per episode (0 for
        inactive seeds; for NaN-poisoned seeds, the steps taken before the
        poisoning).
    """

    returns: np.ndarray
    lengths: np.ndarray


def episode_seed(seed: int, s: int, e: int) -> int:
    """Reset seed of episode ``e`` of seed ``s`` for evaluation run ``seed``.

    Exposed so that reference (sequential) evaluations can reproduce exactly
    the same initial states.
    """
    return seed * EVAL_RUN_SEED_STRIDE + s * _SEED_STRIDE + e


class Evaluator:
    """Holds S*E environments (one `BatchedEnvs`) and evaluates a batched policy on them.

    Environments are created once per instance and reused by every :meth:`run`, because
    MuJoCo env construction is far more expensive than a reset and training evaluates many
    times. Env ``(s, e)`` is row ``s * E + e`` of ``stepper``.
    """

    def __init__(
        self,
        env: EvalEnv | str,
        num_seeds: int,
        num_episodes: int,
        max_episode_steps: int = 1000,
    ) -> None:
        if num_seeds < 1 or num_episodes < 1:
            raise ValueError(
                f"num_seeds and num_episodes must be >= 1, got {num_seeds}, {num_episodes}"
            )
        if num_episodes > _SEED_STRIDE:
            # Beyond this, derived reset seeds of neighbouring seeds would collide.
            raise ValueError(f"num_episodes must be <= {_SEED_STRIDE}, got {num_episodes}")
        self.env = as_eval_env(env)
        self.gym_id = self.env.gym_id
        self.num_seeds = num_seeds
        self.num_episodes = num_episodes
        self.max_episode_steps = max_episode_steps
        self.stepper = BatchedEnvs(self.env, num_seeds * num_episodes, max_episode_steps)
        self.obs_dim: int = self.stepper.obs_dim
        self.act_dim: int = self.stepper.act_dim
        self._closed = False

    def run(
        self,
        policy: Callable[[np.ndarray], Any],
        seed: int,
        active: np.ndarray | None = None,
        first_seed: int = 0,
    ) -> EvalResult:
        """Evaluates ``policy`` on all S*E episodes in lockstep.

        Args:
          policy: maps float32 observations (S, E, obs_dim) to actions
            (S, E, act_dim) (numpy or jax array). Called exactly once per
            lockstep step; rows of finished or inactive envs are filler (last
            observation, or zeros for inactive seeds) and their actions ignored.
          seed: evaluation seed; env (s, e) is reset with
            ``episode_seed(seed, s, e)``.
          active: optional bool (S,) mask. Inactive seeds are neither reset nor
            stepped and get NaN returns.
          first_seed: the index of seed row 0 in the whole run (a process evaluating
            its own block of a multi-process run): env (s, e) is reset with
            ``episode_seed(seed, first_seed + s, e)``, as in a one-process run.

        Returns:
          EvalResult with (S, E) returns and lengths.
        """
        if self._closed:
            raise RuntimeError("Evaluator is closed")
        S, E = self.num_seeds, self.num_episodes
        if active is None:
            active = np.ones((S,), dtype=bool)
        else:
            active = np.asarray(active, dtype=bool)
            if active.shape != (S,):
                raise ValueError(f"active must have shape ({S},), got {active.shape}")

        lengths = np.zeros((S, E), dtype=np.int64)
        poisoned = ~active
        stepper = self.stepper
        # Zeros for inactive seeds: they are never reset, and a finite filler
        # keeps a (possibly diverged) batched actor free of garbage inputs.
        stepper.obs[:] = 0.0
        stepper.episode_return[:] = 0.0
        which = [s * E + e for s in range(S) if active[s] for e in range(E)]
        stepper.reset([episode_seed(seed, first_seed + i // E, i % E) for i in which], which)
        running = np.repeat(active, E).reshape(S, E)

        while running.any():
            # Copy so a policy that keeps a reference never sees later mutation.
            actions = np.asarray(policy(stepper.obs.reshape(S, E, -1).copy()))
            if actions.shape != (S, E, self.act_dim):
                raise ValueError(
                    f"policy returned shape {actions.shape}, expected {(S, E, self.act_dim)}"
                )
            # A diverged actor must not feed NaN/inf into MuJoCo (it would
            # corrupt the sim state or raise); the whole seed is discarded since
            # its episodes all come from the same broken network. Only running
            # envs count: actions of finished envs are ignored anyway.
            bad_env = ~np.isfinite(actions).all(axis=-1) & running
            bad_seed = bad_env.any(axis=1)
            if bad_seed.any():
                poisoned |= bad_seed
                running[bad_seed] = False
            flat = np.where(running[..., None], actions, 0.0).reshape(S * E, -1)
            lengths += running
            _, ended, _ = stepper.step(flat, active=running.ravel(), auto_reset=False)
            running &= ~ended.reshape(S, E)

        returns = stepper.episode_return.reshape(S, E).copy()
        returns[poisoned] = np.nan
        return EvalResult(returns=returns, lengths=lengths)

    def close(self) -> None:
        """Closes all environments; safe to call more than once."""
        if self._closed:
            return
        self.stepper.close()
        self._closed = True

    def __enter__(self) -> "Evaluator":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def evaluate(
    policy: Callable[[np.ndarray], Any],
    env: EvalEnv | str,
    num_seeds: int,
    num_episodes: int,
    seed: int = 0,
    max_episode_steps: int = 1000,
    active: np.ndarray | None = None,
) -> EvalResult:
    """One-shot evaluation: builds an :class:`Evaluator`, runs it, closes it.

    See :meth:`Evaluator.run` for the meaning of the arguments; returns an
    EvalResult with (num_seeds, num_episodes) returns and lengths.
    """
    with Evaluator(env, num_seeds, num_episodes, max_episode_steps) as ev:
        return ev.run(policy, seed=seed, active=active)


def return_statistics(
    returns: np.ndarray,
    normalize: Callable[[float], float] | None = None,
) -> dict[str, Any]:
    """Aggregates (S, E) episode returns into per-seed and across-seed statistics.

    Args:
      returns: (S, E) episode returns; NaN rows mark discarded seeds.
      normalize: optional map from a raw return to a normalized score (e.g.
        D4RL-style ``100 * (r - random) / (expert - random)``). It is applied
        to each per-seed mean return, which equals the mean of per-episode
        scores for the usual affine normalizers.

    Returns:
      dict with
        ``per_seed_return``: (S,) mean return per seed (NaN for NaN seeds),
        ``return_mean`` / ``return_std``: mean and std (ddof=0) over the
          non-NaN per-seed means,
        ``num_valid_seeds``: number of non-NaN seeds,
      and, if ``normalize`` is given, ``per_seed_score`` (S,), ``score_mean``,
      ``score_std`` computed the same way.
    """
    returns = np.asarray(returns, dtype=np.float64)
    if returns.ndim != 2:
        raise ValueError(f"returns must be (S, E), got shape {returns.shape}")
    # Plain mean over episodes: one NaN episode invalidates the seed on purpose.
    per_seed = returns.mean(axis=1)
    valid = ~np.isnan(per_seed)
    mean, std, _ = finite_mean_std(per_seed)
    out: dict[str, Any] = {
        "per_seed_return": per_seed,
        "return_mean": mean,
        "return_std": std,
        "num_valid_seeds": int(valid.sum()),
    }
    if normalize is not None:
        # Element-wise so scalar-only normalizers work; NaN seeds skip the call
        # in case the normalizer rejects NaN.
        scores = np.array(
            [float(normalize(float(r))) if ok else np.nan for r, ok in zip(per_seed, valid)],
            dtype=np.float64,
        )
        s_mean, s_std, _ = finite_mean_std(scores)
        out.update(per_seed_score=scores, score_mean=s_mean, score_std=s_std)
    return out
