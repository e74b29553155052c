"""Networks: the rank-one layer, the MIMO critic, the naive ensemble critic, the actors
(tanh-Gaussian; deterministic and tanh-mean Gaussian for TD3-BC and IQL), a state value.

Axis convention: member axis first. A critic takes ``obs (K, N, obs_dim)`` and
``act (K, N, act_dim)`` -- member k sees row k -- and returns ``q (K, N)``. With ``tile``
batching every member sees the same N = B rows; with ``split`` each sees its own N = B / K.
Given ``member_idx (B,)`` instead, a critic takes ``obs (B, obs_dim)``, ``act (B, act_dim)``
and returns ``q (B,)``: sample b evaluated by member ``member_idx[b]`` only.
"""

from __future__ import annotations

from typing import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

Initializer = Callable[..., jax.Array]

# PyTorch-Linear style fan-in uniform, U(+-1/sqrt(fan_in)), as in EDAC / CORL.
fan_in_uniform = nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")
hidden_bias = nn.initializers.constant(0.1)


def small_uniform(scale: float = 3e-3) -> Initializer:
    """U(-scale, scale): the EDAC / CORL init of the last layer (weights and bias)."""

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -scale, scale)

    return init


def random_sign(key, shape, dtype=jnp.float32) -> jax.Array:
    """+-1 with p = 1/2: fast weights start as random signs, the only source of member
    diversity (an all-ones init would keep every member identical forever)."""
    return jax.random.rademacher(key, shape, dtype)


class RankOneDense(nn.Module):
    """Dense layer of K members sharing ``W``: ``W_k = W o (v_k s_k^T)``.

    Parameters: ``kernel W (m, n)``, ``fast_in V (K, m)``, ``fast_out S (K, n)``,
    ``bias B (K, n)`` -- ``mn + K(m + 2n)`` numbers. Computed as ``((X o V) W) o S + B``,
    never forming ``W_k``.

    Input ``x (K, N, m)`` -> ``(K, N, n)``; or with ``member_idx (B,)``, ``x (B, m)`` ->
    ``(B, n)`` using each row's own member (fast weights gathered per row).

    With K = 1 the layer is one dense layer: the single member's kernel
    ``W o (v s^T)`` is formed (an ``(m, n)`` product, no bigger than the activations at
    B = m) and applied with one GEMM, skipping the two element-wise products on the
    activations and their backward. Same parameters (names, shapes, count) and the same
    function as the general path, to float rounding.
    """

    features: int
    num_members: int
    kernel_init: Initializer = fan_in_uniform
    bias_init: Initializer = hidden_bias
    dense_when_single: bool = True  # the K = 1 fast path (False: the general path)

    @nn.compact
    def __call__(self, x: jax.Array, member_idx: jax.Array | None = None) -> jax.Array:
        k, m, n = self.num_members, x.shape[-1], self.features
        kernel = self.param("kernel", self.kernel_init, (m, n))
        fast_in = self.param("fast_in", random_sign, (k, m))
        fast_out = self.param("fast_out", random_sign, (k, n))
        bias = self.param("bias", lambda key, shape: self.bias_init(key, shape), (k, n))
        if k == 1 and self.dense_when_single:  # member_idx can only be 0: the same dense layer for every row
            return x @ (kernel * (fast_in[0][:, None] * fast_out[0][None, :])) + bias[0]
        if member_idx is None:
            # One (K*N, m) @ (m, n) GEMM: XLA's CPU batched-dot path for the 3-D einsum was
            # measured slower, most of all under the seed vmap.
            rows = (x * fast_in[:, None, :]).reshape(-1, m) @ kernel
            return rows.reshape(k, -1, n) * fast_out[:, None, :] + bias[:, None, :]
        h = (x * fast_in[member_idx]) @ kernel
        return h * fast_out[member_idx] + bias[member_idx]


class MIMOCritic(nn.Module):
    """K Q-heads from one stack of rank-one layers (ReLU). ``layer_norm``: a LayerNorm
    after every hidden ReLU, normalising each member's row over its features; its scale
    and offset are shared by the members (as ``W`` is), so the parameter count stays
    about one net's."""

    hidden_dims: Sequence[int]
    num_members: int
    layer_norm: bool = False

    @nn.compact
    def __call__(self, obs: jax.Array, act: jax.Array,
                 member_idx: jax.Array | None = None) -> jax.Array:
        x = jnp.concatenate([obs, act], axis=-1)
        for width in self.hidden_dims:
            x = nn.relu(RankOneDense(width, self.num_members)(x, member_idx))
            if self.layer_norm:
                x = nn.LayerNorm()(x)
        q = RankOneDense(1, self.num_members, kernel_init=small_uniform(),
                         bias_init=small_uniform())(x, member_idx)
        return q[..., 0]


def _hidden_layers(x: jax.Array, hidden_dims: Sequence[int], layer_norm: bool = False
                   ) -> jax.Array:
    """ReLU dense layers (fan-in uniform, bias 0.1), each followed by a LayerNorm when
    ``layer_norm`` (after the ReLU, as ReBRAC's critic). Called inside a module's compact
    ``__call__``, they are that module's ``Dense_0``, ``Dense_1``, ... (and
    ``LayerNorm_0``, ...) in order; without ``layer_norm`` the parameters are unchanged."""
    for width in hidden_dims:
        x = nn.relu(nn.Dense(width, kernel_init=fan_in_uniform, bias_init=hidden_bias)(x))
        if layer_norm:
            x = nn.LayerNorm()(x)
    return x


def _output_layer(x: jax.Array, features: int) -> jax.Array:
    """The last dense layer, U(+-3e-3) weights and bias (EDAC / CORL)."""
    return nn.Dense(features, kernel_init=small_uniform(), bias_init=small_uniform())(x)


class _QNet(nn.Module):
    hidden_dims: Sequence[int]
    layer_norm: bool = False

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        return _output_layer(_hidden_layers(x, self.hidden_dims, self.layer_norm), 1)[..., 0]


class EnsembleCritic(nn.Module):
    """The naive ensemble (SAC-N): K independent dense nets, vmapped over the member axis.

    ``K * sum(mn + n)`` parameters. With ``member_idx`` it evaluates all K heads and picks
    one per row, so the backward pass still costs K members: a dense ensemble has no shared
    weights to gather from (this is the baseline the arg-min backward is compared with).
    ``layer_norm``: a LayerNorm after every hidden ReLU of each member (ReBRAC's critic;
    its scale and offset are per member too).
    """

    hidden_dims: Sequence[int]
    num_members: int
    layer_norm: bool = False

    @nn.compact
    def __call__(self, obs: jax.Array, act: jax.Array,
                 member_idx: jax.Array | None = None) -> jax.Array:
        nets = nn.vmap(_QNet, variable_axes={"params": 0}, split_rngs={"params": True},
                       in_axes=0, out_axes=0, axis_size=self.num_members)(self.hidden_dims,
                                                                          self.layer_norm)
        if member_idx is None:
            return nets(jnp.concatenate([obs, act], axis=-1))
        x = jnp.concatenate([obs, act], axis=-1)
        q_all = nets(jnp.broadcast_to(x, (self.num_members,) + x.shape))  # (K, B)
        return jnp.take_along_axis(q_all, member_idx[None, :], axis=0)[0]


class TanhGaussianActor(nn.Module):
    """Gaussian policy squashed by tanh; returns ``(mean, log_std)`` of the pre-tanh Gaussian."""

    hidden_dims: Sequence[int]
    act_dim: int
    log_std_min: float = -5.0
    log_std_max: float = 2.0

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        x = _hidden_layers(obs, self.hidden_dims)
        mean, log_std = _output_layer(x, self.act_dim), _output_layer(x, self.act_dim)
        return mean, jnp.clip(log_std, self.log_std_min, self.log_std_max)


class DeterministicActor(nn.Module):
    """``a = tanh(f(s))``: a deterministic policy (TD3-BC's actor), ``(B, o) -> (B, a)``."""

    hidden_dims: Sequence[int]
    act_dim: int

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        return jnp.tanh(_output_layer(_hidden_layers(obs, self.hidden_dims), self.act_dim))


class GaussianActor(nn.Module):
    """A Gaussian policy whose mean is squashed by tanh and whose log std is one learned
    vector for all states (IQL's policy): ``(B, o) -> (mean (B, a), log_std (B, a))``,
    the log std clipped into ``[log_std_min, log_std_max]``. The distribution itself is
    not squashed, so a dataset action's log-likelihood needs no inverse tanh."""

    hidden_dims: Sequence[int]
    act_dim: int
    log_std_min: float = -5.0
    log_std_max: float = 2.0

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        mean = jnp.tanh(_output_layer(_hidden_layers(obs, self.hidden_dims), self.act_dim))
        log_std = self.param("log_std", nn.initializers.zeros, (self.act_dim,))
        log_std = jnp.clip(log_std, self.log_std_min, self.log_std_max)
        return mean, jnp.broadcast_to(log_std, mean.shape)


class StateValue(nn.Module):
    """``V(s)``: one dense net on the observation, ``(B, o) -> (B,)`` (IQL's value)."""

    hidden_dims: Sequence[int]

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        return _QNet(self.hidden_dims)(obs)


def gaussian_log_prob(u: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """``log N(u; mean, exp(log_std)^2)`` summed over the last axis: ``(..., a) -> (...)``."""
    z = (u - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z**2 - log_std - 0.5 * jnp.log(2 * jnp.pi), axis=-1)


def _tanh_log_det(u: jax.Array) -> jax.Array:
    # log(1 - tanh(u)^2), written so it stays finite for large |u|.
    return jnp.sum(2.0 * (jnp.log(2.0) - u - jax.nn.softplus(-2.0 * u)), axis=-1)


def sample_action(key: jax.Array, mean: jax.Array, log_std: jax.Array,
                  std_scale: float = 1.0) -> tuple[jax.Array, jax.Array]:
    """Reparameterised ``a = tanh(mean + std_scale * std * eps)`` and ``log pi(a|s)``
    (summed over dims) under the policy's own std whatever ``std_scale``."""
    u = mean + std_scale * jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)
    return jnp.tanh(u), gaussian_log_prob(u, mean, log_std) - _tanh_log_det(u)


def action_log_prob_parts(mean: jax.Array, log_std: jax.Array, action: jax.Array,
                          eps: float = 1e-6) -> tuple[jax.Array, jax.Array]:
    """``log pi(a|s)`` of given (dataset) actions ``(..., a)`` in its two parts ``(...)``:
    the Gaussian log-density of ``u = atanh(a)`` (the action clipped into ``(-1 + eps,
    1 - eps)`` so actions at the bounds stay finite) and the tanh Jacobian term
    ``-sum log(1 - a^2)``. The Jacobian term does not depend on the policy (no gradient
    reaches the actor through it), but it dominates the value where actions sit at the
    bounds: about 13 nats per coordinate at ``eps = 1e-6``."""
    a = jnp.clip(action, -1.0 + eps, 1.0 - eps)
    return gaussian_log_prob(jnp.arctanh(a), mean, log_std), -jnp.sum(jnp.log1p(-a**2), axis=-1)


def action_log_prob(mean: jax.Array, log_std: jax.Array, action: jax.Array,
                    eps: float = 1e-6) -> jax.Array:
    """``log pi(a|s)`` of given (dataset) actions: the sum of ``action_log_prob_parts``."""
    gauss, jacobian = action_log_prob_parts(mean, log_std, action, eps)
    return gauss + jacobian


def make_critic(kind: str, hidden_dims: Sequence[int], num_members: int,
                layer_norm: bool = False) -> nn.Module:
    """The critic named by ``config.critic_of(algo)``: ``mimo`` or ``ensemble``, with a
    LayerNorm after every hidden ReLU when ``layer_norm``."""
    if kind == "mimo":
        return MIMOCritic(tuple(hidden_dims), num_members, layer_norm)
    if kind == "ensemble":
        return EnsembleCritic(tuple(hidden_dims), num_members, layer_norm)
    raise ValueError(f"unknown critic {kind!r}; expected 'mimo' or 'ensemble'")


def tile_members(x: jax.Array, num_members: int) -> jax.Array:
    """``(B, ...) -> (K, B, ...)``: every member sees the whole batch."""
    return jnp.broadcast_to(x, (num_members,) + x.shape)


def split_members(x: jax.Array, num_members: int) -> jax.Array:
    """``(B, ...) -> (K, B / K, ...)``: member k sees rows ``k*B/K .. (k+1)*B/K - 1``."""
    return x.reshape((num_members, x.shape[0] // num_members) + x.shape[1:])


def _layer_norm_count(dims: Sequence[int]) -> int:
    """A scale and an offset per feature of every hidden layer."""
    return sum(2 * n for n in dims[1:-1])


def mimo_param_count(dims: Sequence[int], num_members: int, layer_norm: bool = False) -> int:
    """``sum_layers (mn + K(m + 2n))`` for layer sizes ``dims = (in, h1, ..., out)``, plus
    ``2n`` per hidden layer with ``layer_norm`` (shared by the members, as ``W`` is)."""
    return (sum(m * n + num_members * (m + 2 * n) for m, n in zip(dims[:-1], dims[1:]))
            + (_layer_norm_count(dims) if layer_norm else 0))


def ensemble_param_count(dims: Sequence[int], num_members: int,
                         layer_norm: bool = False) -> int:
    """``K sum_layers (mn + n)`` for a naive ensemble of dense nets, plus ``K 2n`` per hidden
    layer with ``layer_norm`` (each member its own)."""
    return num_members * (sum(m * n + n for m, n in zip(dims[:-1], dims[1:]))
                          + (_layer_norm_count(dims) if layer_norm else 0))
