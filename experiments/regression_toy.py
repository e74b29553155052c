"""The paper's toy 1-D regression (§6, "Uncertainty quantification ability").

A noisy sinusoid is observed on ``[-7, 7]``; a rank-one MIMO network (the critic's
``RankOneDense`` stack with a scalar input instead of ``(s, a)``) is fitted with every head
seeing every point (``tile`` batching) and queried on ``[-10, 10]``. The heads agree where
there is data and fan out where there is none: the spread across heads is the MIMO-Q
uncertainty signal, here made visible in one dimension.

Pure functions only; flags, plotting and files live in ``experiments/regression.py``.
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from mimoq_jax.networks import RankOneDense, fan_in_uniform, small_uniform, tile_members

TRAIN_RANGE: tuple[float, float] = (-7.0, 7.0)  # the paper's training inputs
TEST_RANGE: tuple[float, float] = (-10.0, 10.0)  # the paper's test inputs


def true_function(x: jax.Array | np.ndarray) -> jax.Array | np.ndarray:
    """The noiseless sinusoid ``sin(x)``; works on any array shape (NumPy or JAX)."""
    return np.sin(x) if isinstance(x, np.ndarray) else jnp.sin(x)


def make_data(key: jax.Array, num_train: int, noise: float,
              x_range: tuple[float, float] = TRAIN_RANGE) -> tuple[jax.Array, jax.Array]:
    """Training set: ``x ~ U(x_range)``, ``y = sin(x) + noise * N(0, 1)``.

    Returns ``x (num_train, 1)`` and ``y (num_train,)``.
    """
    kx, ky = jax.random.split(key)
    x = jax.random.uniform(kx, (num_train, 1), minval=x_range[0], maxval=x_range[1])
    y = true_function(x[:, 0]) + noise * jax.random.normal(ky, (num_train,))
    return x, y


class RegressionMIMO(nn.Module):
    """K regression heads from one stack of rank-one layers: ``x (K, N, 1) -> (K, N)``.

    The same layers as ``MIMOCritic`` (ReLU between ``RankOneDense`` layers, fast weights
    initialised to random signs), but with a fan-in uniform last layer: the critic's tiny
    ``U(+-3e-3)`` output init is there to keep early TD targets small, which a plain
    regression does not need, and a full-size init lets the heads start apart.
    """

    hidden_dims: Sequence[int]
    num_members: int
    small_output_init: bool = False  # True: exactly the critic's output-layer init

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for width in self.hidden_dims:
            x = nn.relu(RankOneDense(width, self.num_members)(x))
        if self.small_output_init:
            out = RankOneDense(1, self.num_members, kernel_init=small_uniform(),
                               bias_init=small_uniform())
        else:
            out = RankOneDense(1, self.num_members, kernel_init=fan_in_uniform,
                               bias_init=nn.initializers.zeros)
        return out(x)[..., 0]


@dataclasses.dataclass(frozen=True)
class FitResult:
    """What ``fit`` returns.

    Attributes:
      params: the trained network's parameters.
      losses: ``(steps,)`` training loss (MSE summed over heads) before each step.
    """

    params: dict
    losses: np.ndarray


def head_mse(model: RegressionMIMO, params: dict, x: jax.Array, y: jax.Array) -> jax.Array:
    """Per-head mean squared error on ``x (N, 1)``, ``y (N,)``: returns ``(K,)``."""
    pred = model.apply({"params": params}, tile_members(x, model.num_members))  # (K, N)
    return jnp.mean((pred - y[None, :]) ** 2, axis=1)


@partial(jax.jit, static_argnames=("model", "steps", "learning_rate"))
def _fit(model: RegressionMIMO, key: jax.Array, x: jax.Array, y: jax.Array, steps: int,
         learning_rate: float) -> tuple[dict, jax.Array]:
    params = model.init(key, tile_members(x, model.num_members))["params"]
    opt = optax.adam(learning_rate)

    def loss_fn(p: dict) -> jax.Array:
        # Summed (not averaged) over heads so each head gets the gradient it would get
        # if trained alone; the shared W receives the sum of all heads' gradients.
        return jnp.sum(head_mse(model, p, x, y))

    def step(carry, _):
        p, opt_state = carry
        loss, grads = jax.value_and_grad(loss_fn)(p)
        updates, opt_state = opt.update(grads, opt_state, p)
        return (optax.apply_updates(p, updates), opt_state), loss

    (params, _), losses = jax.lax.scan(step, (params, opt.init(params)), None, length=steps)
    return params, losses


def fit(model: RegressionMIMO, key: jax.Array, x: jax.Array, y: jax.Array, steps: int,
        learning_rate: float = 3e-3) -> FitResult:
    """Initialise and train ``model`` full-batch with Adam for ``steps`` steps.

    Every head sees all of ``x (N, 1)``, ``y (N,)`` (``tile`` batching); the whole loop is
    one jitted ``lax.scan``.
    """
    params, losses = _fit(model, key, x, y, steps, learning_rate)
    return FitResult(params=params, losses=np.asarray(losses))


def predict(model: RegressionMIMO, params: dict, x: jax.Array) -> jax.Array:
    """Every head's prediction at ``x (N, 1)``: returns ``(K, N)``."""
    return model.apply({"params": params}, tile_members(x, model.num_members))


def spread_stats(x: np.ndarray, preds: np.ndarray,
                 train_range: tuple[float, float] = TRAIN_RANGE) -> dict[str, float]:
    """Mean std across heads inside ``train_range`` and outside it.

    Args:
      x: ``(N,)`` test inputs (an evenly spaced grid, so a mean over points is a mean
        over the interval).
      preds: ``(K, N)`` head predictions.

    Returns ``spread_inside``, ``spread_outside`` and ``ratio = outside / inside``.
    """
    spread = np.std(np.asarray(preds), axis=0)  # (N,)
    inside = (x >= train_range[0]) & (x <= train_range[1])
    if not inside.any() or inside.all():
        raise ValueError("the test grid must have points both inside and outside "
                         f"the training range {train_range}")
    s_in, s_out = float(np.mean(spread[inside])), float(np.mean(spread[~inside]))
    return {"spread_inside": s_in, "spread_outside": s_out,
            "ratio": s_out / s_in if s_in > 0 else float("inf")}
