"""Training metrics over fixed windows of steps, the same however the steps were chunked.

A chunk hands back every step's metrics ``(R, T, ...)``; a ``Window`` adds them to its
per-row totals one step after another, in float64 (``np.cumsum`` accumulates in order,
where ``np.sum`` would pair values up differently for different chunk lengths). So a
window's totals -- and the records' means made from them -- are the same numbers for any
cut of its steps into chunks, and after a checkpoint round trip (``to_arrays`` /
``from_arrays``). This is the one reduction of per-step metrics (records, status lines,
``reduce``): actor metrics over the steps that ran the actor, ``q_abs_max`` as a max,
``nonfinite`` as a count, every other metric as a mean.
"""

from __future__ import annotations

import dataclasses

import numpy as np

# Every agent's actor-step metrics (MIMO-Q's family, then TD3-BC's, ReBRAC's): zeros on
# the steps that skip the actor, so they are averaged over the steps that ran it only. An
# agent whose actor steps every update (BC, IQL) has ``policy_updated = 1`` throughout.
ACTOR_METRICS = ("actor_loss", "alpha_loss", "entropy", "log_likelihood_data",
                 "log_likelihood_gauss", "log_likelihood_jacobian", "bc_term", "q_pi_min",
                 "beta_effective", "td3bc_lambda", "td3bc_bc_loss", "td3bc_q_pi",
                 "rebrac_lambda", "rebrac_bc", "rebrac_q_pi")
MAX_METRICS = ("q_abs_max",)
COUNT_METRICS = ("nonfinite",)
POLICY_FLAG = "policy_updated"  # 1 on a step that ran the actor (and temperature) step


@dataclasses.dataclass(frozen=True)
class Window:
    """``steps`` steps added so far; ``totals`` per metric ``(R, ...)`` float64: sums
    (maxima for ``MAX_METRICS``; actor metrics summed over the steps that ran the actor);
    ``policy_steps (R,)`` how many steps ran the actor."""

    steps: int = 0
    totals: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    policy_steps: np.ndarray | None = None


def _in_order_sum(start: np.ndarray | None, values: np.ndarray) -> np.ndarray:
    """``start + values[:, 0] + values[:, 1] + ...`` evaluated left to right, per row."""
    start = np.zeros_like(values[:, 0]) if start is None else start
    return np.cumsum(np.concatenate([start[:, None], values], axis=1), axis=1)[:, -1]


def add(window: Window, per_step: dict[str, np.ndarray], n: int) -> Window:
    """``window`` plus the first ``n`` steps of a chunk's ``per_step`` metrics
    (``(R, T, ...)`` each, ``T >= n``; the steps past ``n`` did not run)."""
    if n == 0:
        return window
    ran_actor = np.asarray(per_step[POLICY_FLAG][:, :n], np.float64)
    totals = {}
    for name, values in per_step.items():
        v = np.asarray(values[:, :n], np.float64)
        before = window.totals.get(name)
        if name in MAX_METRICS:
            top = v.max(axis=1)
            totals[name] = top if before is None else np.maximum(before, top)
            continue
        if name in ACTOR_METRICS:
            v = v * ran_actor.reshape(ran_actor.shape + (1,) * (v.ndim - 2))
        totals[name] = _in_order_sum(before, v)
    return Window(window.steps + n, totals,
                  _in_order_sum(window.policy_steps, ran_actor))


def means(window: Window) -> dict[str, np.ndarray]:
    """Each metric's value over the window, per row; an actor metric is NaN for a row
    whose window ran no actor step."""
    out = {}
    for name, total in window.totals.items():
        if name in MAX_METRICS or name in COUNT_METRICS:
            out[name] = total
        elif name in ACTOR_METRICS:
            count = window.policy_steps.reshape(
                window.policy_steps.shape + (1,) * (total.ndim - 1))
            with np.errstate(invalid="ignore", divide="ignore"):
                out[name] = np.where(count > 0, total / np.maximum(count, 1), np.nan)
        else:
            out[name] = total / window.steps
    return out


def reduce(per_step: dict[str, np.ndarray], n: int) -> dict[str, np.ndarray]:
    """The first ``n`` steps of per-step metrics ``(R, T, ...)`` as one value per row
    ``(R, ...)``: the means of a window of just those steps."""
    return means(add(Window(), per_step, n))


def to_arrays(window: Window, prefix: str) -> dict[str, np.ndarray]:
    """The window as named arrays (for a checkpoint), every name starting ``prefix.``."""
    out = {f"{prefix}.steps": np.asarray(window.steps, np.int64)}
    if window.policy_steps is not None:
        out[f"{prefix}.policy_steps"] = window.policy_steps
    out.update({f"{prefix}.total.{k}": v for k, v in window.totals.items()})
    return out


def from_arrays(arrays: dict[str, np.ndarray], prefix: str) -> Window | None:
    """The window ``to_arrays`` wrote under ``prefix``; None when it is not there (a
    checkpoint written before windows were saved)."""
    if f"{prefix}.steps" not in arrays:
        return None
    head = f"{prefix}.total."
    totals = {k[len(head):]: np.asarray(v, np.float64) for k, v in arrays.items()
              if k.startswith(head)}
    policy = arrays.get(f"{prefix}.policy_steps")
    return Window(int(arrays[f"{prefix}.steps"]), totals,
                  None if policy is None else np.asarray(policy, np.float64))
