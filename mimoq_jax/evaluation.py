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
import warnings
from typing import Any, Callable

import gymnasium
import numpy as np

__all__ = ["EvalResult", "Evaluator", "evaluate", "summarize", "episode_seed"]

# Seeds are derived as seed * _RUN_STRIDE + s * _SEED_STRIDE + e. The run stride
# is a prime so consecutive evaluation seeds don't hit easily-aligned offsets;
# uniqueness within one run only needs e < _SEED_STRIDE.
_RUN_STRIDE = 100003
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
    return seed * _RUN_STRIDE + s * _SEED_STRIDE + e


class Evaluator:
    """Holds S*E environments and evaluates a batched policy on them.

    Environments are created once per ``(gym_id, num_seeds, num_episodes,
    max_episode_steps)`` key, i.e. once per instance, and reused by every
    :meth:`run`, because MuJoCo env construction is far more expensive than a
    reset and training evaluates many times.
    """

    def __init__(
        self,
        gym_id: str,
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
        self.key: tuple[str, int, int, int] = (
            gym_id,
            num_seeds,
            num_episodes,
            max_episode_steps,
        )
        self.gym_id = gym_id
        self.num_seeds = num_seeds
        self.num_episodes = num_episodes
        self.max_episode_steps = max_episode_steps
        # envs[s][e]; a nested list (not an object array) keeps indexing obvious.
        self.envs: list[list[gymnasium.Env]] = [
            [
                gymnasium.make(gym_id, max_episode_steps=max_episode_steps)
                for _ in range(num_episodes)
            ]
            for _ in range(num_seeds)
        ]
        env0 = self.envs[0][0]
        obs_space, act_space = env0.observation_space, env0.action_space
        if not isinstance(obs_space, gymnasium.spaces.Box) or len(obs_space.shape) != 1:
            raise ValueError(f"need a flat Box observation space, got {obs_space}")
        if not isinstance(act_space, gymnasium.spaces.Box) or len(act_space.shape) != 1:
            raise ValueError(f"need a flat Box action space, got {act_space}")
        self.obs_dim: int = int(obs_space.shape[0])
        self.act_dim: int = int(act_space.shape[0])
        self._act_low = np.asarray(act_space.low, dtype=np.float64)
        self._act_high = np.asarray(act_space.high, dtype=np.float64)
        self._act_dtype = act_space.dtype
        self._closed = False

    def run(
        self,
        policy: Callable[[np.ndarray], Any],
        seed: int,
        active: np.ndarray | None = None,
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

        returns = np.zeros((S, E), dtype=np.float64)
        lengths = np.zeros((S, E), dtype=np.int64)
        returns[~active] = np.nan
        # Zeros for inactive seeds: they are never reset, and a finite filler
        # keeps a (possibly diverged) batched actor free of garbage inputs.
        obs = np.zeros((S, E, self.obs_dim), dtype=np.float32)
        running = np.zeros((S, E), dtype=bool)
        for s in range(S):
            if not active[s]:
                continue
            for e in range(E):
                o, _ = self.envs[s][e].reset(seed=episode_seed(seed, s, e))
                obs[s, e] = o
                running[s, e] = True

        while running.any():
            # Copy so a policy that keeps a reference never sees later mutation.
            actions = np.asarray(policy(obs.copy()))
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
                returns[bad_seed] = np.nan
                running[bad_seed] = False
            clipped = np.clip(actions.astype(np.float64), self._act_low, self._act_high)
            clipped = clipped.astype(self._act_dtype)
            for s, e in zip(*np.nonzero(running)):
                o, r, terminated, truncated, _ = self.envs[s][e].step(clipped[s, e])
                obs[s, e] = o
                returns[s, e] += float(r)
                lengths[s, e] += 1
                if terminated or truncated:
                    running[s, e] = False

        return EvalResult(returns=returns, lengths=lengths)

    def close(self) -> None:
        """Closes all environments; safe to call more than once."""
        if self._closed:
            return
        for row in self.envs:
            for env in row:
                env.close()
        self._closed = True

    def __enter__(self) -> "Evaluator":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def evaluate(
    policy: Callable[[np.ndarray], Any],
    gym_id: str,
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
    with Evaluator(gym_id, num_seeds, num_episodes, max_episode_steps) as ev:
        return ev.run(policy, seed=seed, active=active)


def _nan_stats(x: np.ndarray) -> tuple[float, float]:
    """nanmean / nanstd (ddof=0) of a 1-D array; NaN (without warnings) if all NaN."""
    with warnings.catch_warnings():
        # All-NaN input (every seed diverged) is a legitimate outcome, not an error.
        warnings.simplefilter("ignore", category=RuntimeWarning)
        return float(np.nanmean(x)), float(np.nanstd(x, ddof=0))


def summarize(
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
    mean, std = _nan_stats(per_seed)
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
        s_mean, s_std = _nan_stats(scores)
        out.update(per_seed_score=scores, score_mean=s_mean, score_std=s_std)
    return out
