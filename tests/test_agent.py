"""Tests for mimoq_jax.config and MIMO-Q's agent, ``algorithms.mimoq.SACAgent`` (init / update /
a chunk / act / diagnostics).

Compiling is what costs here (a tiny update takes seconds to compile and milliseconds to
run), so one agent and one set of jitted functions serve most tests; ``test_seeds.py``
reuses them (same shapes hit the same compiled executables).
"""

from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mimoq_jax import seeds, windows
from mimoq_jax.algorithms import make_agent
from mimoq_jax.algorithms.common import critic_loss
from mimoq_jax.algorithms.mimoq import SACAgent, TrainState, critic_target
from mimoq_jax.config import DATASET_KINDS, Config, preset_for, preset_names
from mimoq_jax.data.replay import sample_batch
from mimoq_jax.networks import sample_action, split_members, tile_members
from tests.random_data import as_batch, random_transitions

OBS, ACT = 3, 2
K = 4
B = 16
N_ROWS = 64
N_STEPS = 5
CFG = Config(num_members=K, hidden_dims=(16,), actor_hidden_dims=(16,), batch_size=B,
             gamma=0.5, tau=0.05, policy_freq=2)
AGENT = make_agent(CFG, OBS, ACT)
# One jitted init for every state in this file (the critic lr is a leaf of the state).
INIT = jax.jit(lambda key, critic_lr: AGENT.init(key, critic_lr=critic_lr))
UPDATE = jax.jit(AGENT.update)
# A chunk of N_STEPS updates, every step's metrics (N_STEPS, ...).
CHUNK = jax.jit(lambda state, data: seeds.masked_update_n(AGENT, state, data, N_STEPS,
                                                          N_STEPS))
DEFAULT_LR = np.float32(CFG.critic_lr)
# The metrics of MIMO-Q's actor / temperature step (zeros on the steps that skip it).
ACTOR_STEP_METRICS = ("actor_loss", "alpha_loss", "entropy", "log_likelihood_data",
                      "log_likelihood_gauss", "log_likelihood_jacobian", "bc_term",
                      "q_pi_min", "beta_effective")


def chunk_means(state: TrainState, data: dict) -> tuple[TrainState, dict]:
    """A chunk of N_STEPS updates, its metrics reduced as a record reduces them."""
    state, per_step = CHUNK(state, data)
    rows = {k: np.asarray(v)[None] for k, v in per_step.items()}
    return state, {k: v[0] for k, v in windows.reduce(rows, N_STEPS).items()}


def make_data(seed: int = 0, n: int = N_ROWS, reward: float | None = None,
              terminal_every: int = 7) -> dict[str, jax.Array]:
    data = random_transitions(n, OBS, ACT, seed, terminal_every=terminal_every)
    if reward is not None:
        data["rewards"] = np.full(n, reward)
    return as_batch(data)


def _leaves_equal(a, b) -> bool:
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(np.array_equal(np.asarray(x), np.asarray(y))
                                      for x, y in zip(la, lb))


@pytest.fixture(scope="module")
def state0() -> TrainState:
    return INIT(jax.random.PRNGKey(0), DEFAULT_LR)


@pytest.fixture(scope="module")
def batches():
    return [make_data(seed=10 + i, n=B) for i in range(3)]


@pytest.fixture(scope="module")
def trajectory(state0, batches):
    """States s0 .. s3 and metrics m0 .. m2 of three jitted updates on fixed batches."""
    states, metrics = [state0], []
    for batch in batches:
        state, info = UPDATE(states[-1], batch)
        states.append(state)
        metrics.append(info)
    return states, metrics


# ------------------------------------------------------------------ config
@pytest.mark.parametrize("overrides, field", [
    ({"num_members": 0}, "K"),
    ({"num_members": -2}, "K"),
    ({"gamma": 0.0}, "gamma"),
    ({"gamma": -0.5}, "gamma"),
    ({"gamma": 1.01}, "gamma"),
    ({"beta": -0.1}, "beta"),
    ({"batching": "split", "batch_size": 10, "num_members": 3}, "divisible"),
    ({"algo": "nope"}, "algo"),
    ({"tau": 0.0}, "tau"),
    ({"policy_freq": 0}, "policy_freq"),
])
def test_config_validate_refuses(overrides, field):
    cfg = dataclasses.replace(CFG, **overrides)
    with pytest.raises(ValueError, match=field):
        cfg.validate()
    with pytest.raises(ValueError):
        make_agent(cfg, OBS, ACT)


def test_config_validate_accepts_edges_and_presets():
    Config().validate()
    dataclasses.replace(CFG, gamma=1.0, beta=0.0, num_members=1).validate()
    dataclasses.replace(CFG, batching="split", batch_size=12, num_members=4).validate()
    for preset in preset_names("mimoq"):
        for kind in DATASET_KINDS:
            dataclasses.replace(Config(), **preset_for("mimoq", kind, preset=preset)).validate()
    with pytest.raises(ValueError):
        preset_for("mimoq", "no-such-dataset")


# ------------------------------------------------------------------ init
def test_init_state(state0):
    assert state0.step.shape == () and state0.step.dtype == jnp.int32
    assert int(state0.step) == 0
    chex.assert_trees_all_equal(state0.target_critic_params, state0.critic_params)
    np.testing.assert_allclose(float(jnp.exp(state0.log_alpha)), CFG.init_alpha, rtol=1e-6)
    np.testing.assert_allclose(float(state0.hparams.target_entropy), -ACT)
    np.testing.assert_allclose(float(state0.hparams.beta), CFG.beta)
    params = state0.critic_params["params"]
    assert len(params) == len(CFG.hidden_dims) + 1
    for layer in params.values():
        for fast in ("fast_in", "fast_out"):
            np.testing.assert_array_equal(np.abs(np.asarray(layer[fast])), 1.0)


# ------------------------------------------------------------------ update
def test_update_jits_and_metrics_finite(trajectory):
    states, metrics = trajectory
    for i, info in enumerate(metrics):
        for name in ("critic_loss", "q_mean", "q_abs_max", "target_mean", "alpha",
                     "policy_updated", *ACTOR_STEP_METRICS):
            assert name in info, name
            chex.assert_shape(info[name], ())
        chex.assert_tree_all_finite(info)
        assert int(states[i + 1].step) == i + 1
    chex.assert_tree_all_finite(states[-1])
    chex.assert_trees_all_equal_structs(states[0], states[-1])


def test_lazy_policy_improvement(trajectory):
    (s0, s1, s2, s3), (m0, m1, m2) = trajectory
    # Step 0: the actor and the temperature are updated.
    assert float(m0["policy_updated"]) == 1.0
    assert not _leaves_equal(s1.actor_params, s0.actor_params)
    assert float(s1.log_alpha) != float(s0.log_alpha)
    # Step 1: actor, log alpha and their optimiser states are bit-identical...
    assert float(m1["policy_updated"]) == 0.0
    assert _leaves_equal(s2.actor_params, s1.actor_params)
    assert np.asarray(s2.log_alpha).tobytes() == np.asarray(s1.log_alpha).tobytes()
    assert _leaves_equal(s2.actor_opt_state, s1.actor_opt_state)
    assert _leaves_equal(s2.alpha_opt_state, s1.alpha_opt_state)
    for name in ACTOR_STEP_METRICS:
        assert float(m1[name]) == 0.0
    # ... while the critic still moves.
    assert not _leaves_equal(s2.critic_params, s1.critic_params)
    assert not _leaves_equal(s1.critic_params, s0.critic_params)
    # Step 2: the actor moves again.
    assert float(m2["policy_updated"]) == 1.0
    assert not _leaves_equal(s3.actor_params, s2.actor_params)
    assert float(s3.log_alpha) != float(s2.log_alpha)
    assert not _leaves_equal(s3.critic_params, s2.critic_params)


def test_target_follows_polyak(trajectory):
    states, _ = trajectory
    tau = CFG.tau
    for old, new in zip(states[:-1], states[1:]):
        expected = jax.tree.map(lambda c, t: tau * c + (1 - tau) * t,
                                new.critic_params, old.target_critic_params)
        chex.assert_trees_all_close(new.target_critic_params, expected, rtol=1e-6, atol=1e-7)
        assert not _leaves_equal(new.target_critic_params, new.critic_params)


def _expected_critic_loss(agent: SACAgent, state: TrainState, batch: dict) -> jax.Array:
    """The critic loss of ``agent.update``'s first step, rebuilt from the public pieces."""
    k = agent.config.num_members
    _, critic_key, _ = jax.random.split(state.key, 3)
    mean, log_std = agent.actor.apply(state.actor_params, batch["next_observations"])
    next_act, next_log_prob = sample_action(critic_key, mean, log_std)
    next_q = agent.critic.apply(state.target_critic_params,
                                tile_members(batch["next_observations"], k),
                                tile_members(next_act, k))
    y = critic_target(batch["rewards"], batch["terminals"], jnp.min(next_q, axis=0),
                      next_log_prob, jnp.exp(state.log_alpha), agent.config.gamma)
    members = tile_members if agent.config.batching == "tile" else split_members
    q = agent.critic.apply(state.critic_params, members(batch["observations"], k),
                           members(batch["actions"], k))
    return critic_loss(q, members(y, k)), q


def test_critic_loss_metric_matches_recomputation(state0, trajectory, batches):
    _, metrics = trajectory
    loss, q = jax.jit(_expected_critic_loss, static_argnums=0)(AGENT, state0, batches[0])
    chex.assert_shape(q, (K, B))
    np.testing.assert_allclose(float(metrics[0]["critic_loss"]), float(loss), rtol=1e-5)
    np.testing.assert_allclose(float(metrics[0]["q_mean"]), float(jnp.mean(q)), rtol=1e-5,
                               atol=1e-7)


def test_actor_step_metrics_are_averaged_over_actor_steps_by_the_reduction():
    assert set(ACTOR_STEP_METRICS) <= set(windows.ACTOR_METRICS)
    state = jax.eval_shape(AGENT.init, jax.random.PRNGKey(0))
    batch = make_data(n=B)
    _, info = jax.eval_shape(AGENT.actor_step, state, batch, jax.random.PRNGKey(1))
    assert set(info) == set(ACTOR_STEP_METRICS)


def test_a_chunk_equals_a_python_loop(state0):
    data = make_data(seed=1)
    state_scan, per_step = CHUNK(state0, data)
    state, infos = state0, []
    for _ in range(N_STEPS):
        key, sample_key = jax.random.split(state.key)
        batch = sample_batch(sample_key, data, B)
        state, info = UPDATE(state.replace(key=key), batch)
        infos.append(info)
    chex.assert_trees_all_close(state_scan, state, rtol=1e-5, atol=1e-6)
    assert int(state_scan.step) == N_STEPS
    for name, values in per_step.items():
        chex.assert_shape(values, (N_STEPS,))
        if name != "nonfinite":
            np.testing.assert_allclose(values, [float(i[name]) for i in infos], rtol=1e-5,
                                       atol=1e-6, err_msg=name)
    assert not np.any(per_step["nonfinite"])
    _, means = chunk_means(state0, data)
    np.testing.assert_allclose(means["critic_loss"],
                               np.mean([float(i["critic_loss"]) for i in infos]), rtol=1e-5)
    # Actor metrics are averaged over the steps that ran the actor (0, 2, 4) only.
    np.testing.assert_allclose(means["actor_loss"],
                               np.mean([float(infos[i]["actor_loss"]) for i in (0, 2, 4)]),
                               rtol=1e-5)
    assert float(means["nonfinite"]) == 0.0


def test_members_still_differ_after_updates(state0):
    state, _ = CHUNK(state0, make_data(seed=2))
    data = make_data(seed=3, n=B)
    for name, layer in state.critic_params["params"].items():
        init_layer = state0.critic_params["params"][name]
        for fast in ("fast_in", "fast_out"):
            f = np.asarray(layer[fast])
            assert not np.array_equal(f, np.asarray(init_layer[fast])), "fast weights frozen"
            for k in range(1, K):
                assert not np.allclose(f[0], f[k])
    q = AGENT.critic.apply(state.critic_params, tile_members(data["observations"], K),
                           tile_members(data["actions"], K))
    assert float(jnp.min(jnp.std(q, axis=0))) > 1e-6


# ------------------------------------------------------------------ variants
def test_split_batching(state0, batches):
    agent = make_agent(dataclasses.replace(CFG, batching="split"), OBS, ACT)
    batch = batches[0]
    # Same critic tree as tile: the state of the tile agent fits.
    state, info = jax.jit(agent.update)(state0, batch)
    chex.assert_tree_all_finite((state, info))
    loss, q = jax.jit(_expected_critic_loss, static_argnums=0)(agent, state0, batch)
    chex.assert_shape(q, (K, B // K))
    np.testing.assert_allclose(float(info["critic_loss"]), float(loss), rtol=1e-5)
    q_split = agent.critic.apply(state.critic_params, split_members(batch["observations"], K),
                                 split_members(batch["actions"], K))
    chex.assert_shape(q_split, (K, B // K))


def test_ensemble_critic_runs(batches):
    agent = make_agent(dataclasses.replace(CFG, algo="sac_n"), OBS, ACT)

    @jax.jit
    def init_and_update(key, batch):
        state = agent.init(key)
        new_state, info = agent.update(state, batch)
        return state, new_state, info

    state, new_state, info = init_and_update(jax.random.PRNGKey(1), batches[0])
    chex.assert_tree_all_finite((new_state, info))
    assert "Vmap_QNet_0" in state.critic_params["params"]
    assert not _leaves_equal(new_state.critic_params, state.critic_params)
    assert not _leaves_equal(new_state.actor_params, state.actor_params)
    assert float(info["policy_updated"]) == 1.0


# ------------------------------------------------------------------ acting / diagnostics
def test_act(trajectory):
    params = trajectory[0][-1].actor_params
    obs = jnp.asarray(np.random.default_rng(5).normal(size=(32, OBS)) * 30, jnp.float32)
    act = jax.jit(AGENT.act)
    a1, a2 = act(params, obs), act(params, obs)
    chex.assert_shape(a1, (32, ACT))
    np.testing.assert_array_equal(np.asarray(a1), np.asarray(a2))
    mean, _ = AGENT.actor.apply(params, obs)
    np.testing.assert_allclose(np.asarray(a1), np.tanh(np.asarray(mean)), rtol=1e-5, atol=1e-6)
    assert float(jnp.max(jnp.abs(a1))) <= 1.0
    sampled = act(params, obs, jax.random.PRNGKey(3))
    chex.assert_shape(sampled, (32, ACT))
    assert float(jnp.max(jnp.abs(sampled))) <= 1.0
    assert not np.array_equal(np.asarray(sampled), np.asarray(a1))


def test_diagnostics_finite(trajectory, batches):
    state = trajectory[0][-1]
    diag = jax.jit(AGENT.diagnostics)(state, batches[1], jax.random.PRNGKey(4))
    for name in ("q_data_mean", "q_data_spread", "q_pi_mean", "q_pi_spread", "ood_spread_gap",
                 "q_data_max"):
        chex.assert_shape(diag[name], ())
    chex.assert_tree_all_finite(diag)
    assert float(diag["q_data_spread"]) > 0 and float(diag["q_pi_spread"]) > 0
    chex.assert_shape(diag["q_pi_per_head"], (K,))
    # Per-head means average to the overall mean; relative spread is spread over mean |Q|.
    np.testing.assert_allclose(float(jnp.mean(diag["q_pi_per_head"])),
                               float(diag["q_pi_mean"]), rtol=1e-5, atol=1e-6)
    q = AGENT.critic.apply(state.critic_params, tile_members(batches[1]["observations"], K),
                           tile_members(batches[1]["actions"], K))
    np.testing.assert_allclose(float(diag["q_data_spread_rel"]),
                               float(diag["q_data_spread"]) / float(jnp.mean(jnp.abs(q))),
                               rtol=1e-4)
    mean, _ = AGENT.actor.apply(state.actor_params, batches[1]["observations"])
    dist = np.linalg.norm(np.tanh(np.asarray(mean)) - np.asarray(batches[1]["actions"]), axis=1)
    np.testing.assert_allclose(float(diag["action_distance"]), dist.mean(), rtol=1e-5)
    # Random-sign fast weights: members differ, so their spread is far from 0.
    assert 0.5 < float(diag["fast_weight_spread"]) < 1.5


def test_beta_q_scaled_weighs_likelihood_by_mean_abs_q(state0, batches):
    """With ``beta_q_scaled`` the likelihood weight is beta x mean |min_k Q(s, a')|: the
    logged effective beta equals that product recomputed from the same sampled actions."""
    agent = make_agent(dataclasses.replace(CFG, beta_q_scaled=True), OBS, ACT)
    state = state0.replace(hparams=state0.hparams.replace(beta=jnp.float32(0.5)))
    _, info = jax.jit(agent.update)(state, batches[0])
    key = jax.random.split(state.key, 3)[2]  # the actor step's key inside ``update``
    mean, log_std = agent.actor.apply(state.actor_params, batches[0]["observations"])
    act_pi, _ = sample_action(key, mean, log_std)
    q_all = agent.critic.apply(state.critic_params, tile_members(batches[0]["observations"], K),
                               tile_members(act_pi, K))
    # The actor step sees the critic after this update's critic step: compare loosely.
    expected = 0.5 * float(jnp.mean(jnp.abs(jnp.min(q_all, axis=0))))
    assert float(info["beta_effective"]) > 0
    np.testing.assert_allclose(float(info["beta_effective"]), expected, rtol=0.2, atol=1e-3)
    _, plain = UPDATE(state, batches[0])
    np.testing.assert_allclose(float(plain["beta_effective"]), 0.5, rtol=1e-6)


# ------------------------------------------------------------------ learning sanity
def test_q_moves_toward_discounted_return():
    """Constant reward 1, no terminals, gamma = 0.5: Q -> 1 / (1 - gamma) = 2, plus the
    entropy bonus. A broken target (e.g. y = 0, or no bootstrap: y = 1) fails the bounds."""
    data = make_data(seed=6, reward=1.0, terminal_every=0)
    state = INIT(jax.random.PRNGKey(7), np.float32(1e-3))
    for _ in range(300 // N_STEPS):
        state, info = chunk_means(state, data)
    q = AGENT.critic.apply(state.critic_params, tile_members(data["observations"], K),
                           tile_members(data["actions"], K))
    q_mean = float(jnp.mean(q))
    assert 0.5 < q_mean < 4.0, q_mean
    assert q_mean > 1.2, "no bootstrapping: Q stuck near the one-step reward"
    # Near the fixed point the regression target and Q agree.
    assert abs(float(info["target_mean"]) - q_mean) < 0.5
    assert float(info["nonfinite"]) == 0.0
