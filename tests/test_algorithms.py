"""Tests for mimoq_jax.algorithms: the registry, the algo/critic config, each algorithm's own
loss term against a plain NumPy loop, and every algorithm under the seed machinery.

Tiny shapes (hidden 16, batch 8) so each jitted update compiles in about a second.
"""

from __future__ import annotations

import dataclasses
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mimoq_jax import seeds, windows
from mimoq_jax.algorithms import (ALGORITHMS, BASELINES, BC, CQL, EDAC, IQL, MIMOQ, PBRL,
                                  SAC_FAMILY, TD3BC, ReBRAC, make_agent, sweepable)
from mimoq_jax.algorithms import cql as cql_lib
from mimoq_jax.algorithms import edac as edac_lib
from mimoq_jax.algorithms import pbrl as pbrl_lib
from mimoq_jax.algorithms.mimoq import BASE_SWEEPABLE, SACAgent
from mimoq_jax.config import (DATASET_KINDS, PRESETS, Config, critic_of, preset_for,
                              preset_reason)
from mimoq_jax.networks import tile_members
from tests.random_data import as_batch, random_transitions

OBS, ACT, B, K = 5, 2, 8, 3
SMALL = dict(hidden_dims=(16,), actor_hidden_dims=(16,), batch_size=B, num_members=K,
             normalize_states=False, normalize_rewards=False)  # the updates on raw batches
# The SAC family (one SACAgent, each with its own critic step), each with a scalar to sweep.
SWEEP = {"mimoq": "beta", "sac_n": "beta", "edac": "eta", "cql": "cql_alpha",
         "pbrl": "pbrl_beta_in"}


def small_config(algo: str, **overrides) -> Config:
    """The algorithm's published settings on 'medium', shrunk to test size."""
    cfg = dataclasses.replace(Config(algo=algo), **preset_for(algo, "medium"))
    return dataclasses.replace(cfg, **{**SMALL, **overrides})


def make_episodes(seed: int = 0, n: int = 64) -> dict[str, np.ndarray]:
    """A host transition dict with episode ends (``timeouts``), for the data transforms."""
    return random_transitions(n, OBS, ACT, seed, timeout_every=8)


def make_batch(seed: int = 0, n: int = B) -> dict[str, jax.Array]:
    return as_batch(random_transitions(n, OBS, ACT, seed, action_bound=0.9, terminal_every=5))


# ------------------------------------------------------------------ registry, config
def test_registry_covers_every_algo():
    assert set(SAC_FAMILY) | set(BASELINES) == set(ALGORITHMS) == {
        "mimoq", "sac_n", "edac", "cql", "pbrl", "bc", "td3_bc", "iql", "rebrac"}
    algorithm = {"mimoq": MIMOQ, "sac_n": MIMOQ, "edac": EDAC, "cql": CQL, "pbrl": PBRL}
    baseline = {"bc": BC, "td3_bc": TD3BC, "iql": IQL, "rebrac": ReBRAC}
    for algo in ALGORITHMS:
        agent = make_agent(small_config(algo), OBS, ACT, make_episodes())
        # the SAC family is one agent with the algorithm's critic step; the rest their own
        if algo in SWEEP:
            assert type(agent) is SACAgent and agent.algorithm is algorithm[algo]
            assert set(BASE_SWEEPABLE) <= set(sweepable(algo)) == set(agent.sweepable())
        else:
            assert type(agent) is baseline[algo]
    assert "eta" in sweepable("edac") and "cql_alpha" in sweepable("cql")
    assert "pbrl_beta_in" in sweepable("pbrl") and "eta" not in sweepable("cql")
    with pytest.raises(ValueError, match="unknown algo"):
        sweepable("bcq")
    with pytest.raises(ValueError, match="SACAgent runs algo edac"):
        SACAgent(small_config("cql"), OBS, ACT, EDAC)


def test_init_refuses_a_scalar_the_algorithm_does_not_have():
    with pytest.raises(TypeError, match="eta cannot be swept"):
        make_agent(small_config("cql"), OBS, ACT).init(jax.random.PRNGKey(0), eta=1.0)


def test_critic_follows_algo_and_is_not_a_setting():
    assert critic_of("mimoq") == "mimo"
    assert {critic_of(a) for a in ALGORITHMS if a != "mimoq"} == {"ensemble"}
    assert "critic" not in {f.name for f in dataclasses.fields(Config)}
    assert not hasattr(Config(), "critic")
    # Only algo names the method: a critic= keyword is refused, naming it.
    with pytest.raises(TypeError, match="critic"):
        Config(critic="ensemble")
    with pytest.raises(TypeError, match="critic"):
        dataclasses.replace(Config(), critic="ensemble")


@pytest.mark.parametrize("overrides, field", [
    ({"algo": "bcq"}, "algo"),
    ({"algo": "edac", "num_members": 1}, "K"),
    ({"algo": "cql", "batching": "split", "batch_size": 10, "num_members": 2}, "MIMO"),
    ({"eta": -1.0}, "eta"),
    ({"cql_num_actions": 0}, "cql_num_actions"),
    ({"cql_temperature": 0.0}, "cql_temperature"),
    ({"pbrl_ood_decay": 0.5}, "pbrl_ood_decay"),
    ({"pbrl_beta_in": -0.1}, "pbrl_beta_in"),
])
def test_config_refuses(overrides, field):
    with pytest.raises(ValueError, match=field):
        Config(**overrides).validate()


def test_every_preset_validates_and_names_its_source():
    for algo in ALGORITHMS:
        for kind in DATASET_KINDS:
            for env in (None, "halfcheetah", "hopper", "walker2d"):
                fields = preset_for(algo, kind, env)
                assert "reason" not in fields
                dataclasses.replace(Config(algo=algo), **fields).validate()
                assert preset_reason(algo, kind, env)
    # the per-environment entry wins over the dataset kind (An et al.: N = 50 on Hopper)
    assert preset_for("edac", "medium", "hopper")["num_members"] == 50
    assert preset_for("edac", "medium-expert", "walker2d")["eta"] == 5.0
    assert preset_for("cql", "medium")["actor_lr"] == 3e-5
    # CORL's CQL normalises states on every MuJoCo set and scales rewards on hopper-medium only
    assert all(preset_for("cql", kind, env)["normalize_states"] for kind in DATASET_KINDS
               for env in ("halfcheetah", "hopper", "walker2d"))
    assert [kind for kind in DATASET_KINDS for env in ("halfcheetah", "hopper", "walker2d")
            if preset_for("cql", kind, env).get("normalize_rewards")] == ["medium"]
    assert preset_for("cql", "medium", "hopper")["normalize_rewards"]
    assert preset_for("pbrl", "expert")["pbrl_ood_start"] == 2.0
    assert preset_for("mimoq", "expert", preset="qscaled") == {
        "num_members": 10, "beta": 1.0, "beta_q_scaled": True, "entropy_bonus": False}
    assert preset_for("mimoq", "expert", preset="paper_ln") == {
        "num_members": 10, "beta": 100.0, "beta_q_scaled": False, "entropy_bonus": True,
        "critic_layer_norm": True, "alpha_max": 1.0, "action_clip_eps": 0.01}
    assert preset_for("mimoq", "expert") == {
        "num_members": 10, "beta": 0.8, "beta_q_scaled": True, "entropy_bonus": True,
        "critic_layer_norm": True, "alpha_max": 1.0, "action_clip_eps": 0.01,
        "bc_term": "squashed_mean"}
    assert all("reason" in entry for table in PRESETS.values() for entry in table.values())
    with pytest.raises(ValueError):
        preset_for("edac", "no-such-dataset")


# ------------------------------------------------------------------ EDAC
def _similarity_loop(grads: np.ndarray) -> float:
    k, b, _ = grads.shape
    total = 0.0
    for row in range(b):
        for i in range(k):
            for j in range(k):
                if i != j:
                    gi, gj = grads[i, row], grads[j, row]
                    total += gi @ gj / (np.linalg.norm(gi) * np.linalg.norm(gj))
    return total / b / (k - 1)


def test_gradient_similarity_matches_a_loop():
    grads = np.random.default_rng(0).normal(size=(4, 6, 3))
    np.testing.assert_allclose(edac_lib.gradient_similarity(jnp.asarray(grads)),
                               _similarity_loop(grads), rtol=1e-5)
    # identical members: cosine 1 for each of the K (K - 1) ordered pairs, / (K - 1) = K
    same = np.repeat(grads[:1], 4, axis=0)
    np.testing.assert_allclose(edac_lib.gradient_similarity(jnp.asarray(same)), 4.0,
                               rtol=1e-5)


def test_edac_term_uses_each_members_own_action_gradient():
    agent = make_agent(small_config("edac"), OBS, ACT)
    state = agent.init(jax.random.PRNGKey(1))
    batch = make_batch()
    obs, act = tile_members(batch["observations"], K), tile_members(batch["actions"], K)
    q, pull = jax.vjp(lambda a: agent.critic.apply(state.critic_params, obs, a), act)
    (grad_a,) = pull(jnp.ones_like(q))
    chex.assert_shape(grad_a, (K, B, ACT))
    for k in range(K):  # member k alone, differentiated on its own
        g_k = jax.grad(lambda a: jnp.sum(agent.critic.apply(
            state.critic_params, obs, act.at[k].set(a))[k]))(act[k])
        np.testing.assert_allclose(grad_a[k], g_k, rtol=1e-5, atol=1e-7)
    _, info = jax.jit(agent.update)(state, batch)
    np.testing.assert_allclose(info["critic_loss"],
                               info["td_loss"] + agent.config.eta * info["edac_similarity"],
                               rtol=1e-5)


# ------------------------------------------------------------------ CQL
def test_conservative_penalty_matches_a_loop():
    rng = np.random.default_rng(2)
    k, m, b, temp = 2, 7, 5, 0.7
    q_s, log_d, q_d = rng.normal(size=(k, m, b)), rng.normal(size=(m, b)), rng.normal(size=(k, b))
    want = np.zeros(k)
    for member in range(k):
        lse = [math.log(sum(math.exp((q_s[member, i, row] - log_d[i, row]) / temp)
                            for i in range(m))) for row in range(b)]
        want[member] = temp * np.mean(lse) - np.mean(q_d[member])
    got = cql_lib.conservative_penalty(jnp.asarray(q_s), jnp.asarray(log_d), jnp.asarray(q_d),
                                       temp)
    chex.assert_shape(got, (k,))
    np.testing.assert_allclose(got, want, rtol=1e-5)


def test_cql_samples_uniform_and_policy_actions_with_their_densities():
    agent = make_agent(small_config("cql", num_members=2, cql_num_actions=4), OBS, ACT)
    state = agent.init(jax.random.PRNGKey(3))
    act, log_d = cql_lib.sampled_actions(agent, state, make_batch(), jax.random.PRNGKey(4))
    chex.assert_shape(act, (12, B, ACT))
    chex.assert_shape(log_d, (12, B))
    np.testing.assert_allclose(log_d[:4], -ACT * math.log(2.0))  # U(-1, 1)^A
    assert np.all(np.abs(np.asarray(act)) <= 1.0)
    assert not np.allclose(act[4:8], act[8:])  # pi(s) and pi(s') samples differ


def test_cql_lagrange_raises_its_weight_while_the_gap_is_exceeded():
    agent = make_agent(small_config("cql", num_members=2, cql_lagrange=True), OBS, ACT)
    state = agent.init(jax.random.PRNGKey(5), cql_target_gap=-100.0)  # always exceeded
    new, info = jax.jit(agent.update)(state, make_batch())
    assert float(new.own.log_alpha_prime) > float(state.own.log_alpha_prime)
    assert float(info["cql_alpha_prime"]) == pytest.approx(1.0)
    state = agent.init(jax.random.PRNGKey(5), cql_target_gap=100.0)  # never reached
    new, _ = jax.jit(agent.update)(state, make_batch())
    assert float(new.own.log_alpha_prime) < float(state.own.log_alpha_prime)


# ------------------------------------------------------------------ PBRL
def test_pbrl_in_distribution_target_matches_a_loop():
    rng = np.random.default_rng(6)
    k, b, gamma, beta_in = 4, 5, 0.9, 0.3
    next_q, r = rng.normal(size=(k, b)), rng.normal(size=b)
    d = np.array([0, 1, 0, 0, 1], float)
    want = np.zeros((k, b))
    for member in range(k):
        for row in range(b):
            column = next_q[:, row]
            std = math.sqrt(sum((x - column.mean()) ** 2 for x in column) / (k - 1))
            want[member, row] = r[row] + gamma * (1 - d[row]) * (next_q[member, row]
                                                                 - beta_in * std)
    got = pbrl_lib.in_distribution_target(jnp.asarray(r), jnp.asarray(d), jnp.asarray(next_q),
                                          beta_in, gamma)
    np.testing.assert_allclose(got, want, rtol=1e-5)


def test_pbrl_ood_target_matches_a_loop():
    rng = np.random.default_rng(7)
    q = rng.normal(size=(3, 6)) + 0.5
    weight = np.array([0.0, 0.5, 1.0, 2.0, 5.0, 0.1])
    want = np.array([[max(q[m, n] - weight[n] * np.std(q[:, n], ddof=1), 0.0)
                      for n in range(6)] for m in range(3)])
    np.testing.assert_allclose(pbrl_lib.ood_target(jnp.asarray(q), jnp.asarray(weight)), want,
                               rtol=1e-5)


def test_pbrl_ood_weight_schedule():
    w = lambda step: float(pbrl_lib.ood_weight(step, 5.0, 1.0, 0.2, 50_000, 1.01))
    assert w(0) == pytest.approx(5.0)
    assert w(25_000) == pytest.approx(3.0)
    assert w(50_000) == pytest.approx(1.0)
    assert w(50_999) == pytest.approx(1.0)
    assert w(51_000) == pytest.approx(1 / 1.01)
    assert w(60_000) == pytest.approx(1 / 1.01**10)
    assert w(10_000_000) == pytest.approx(0.2)
    constant = lambda step: float(pbrl_lib.ood_weight(step, 2.0, 2.0, 2.0, 50_000, 1.01))
    assert constant(0) == constant(10**6) == pytest.approx(2.0)  # the expert setting


def test_pbrl_prior_stays_fixed_and_shifts_q():
    agent = make_agent(small_config("pbrl", pbrl_prior_scale=1.0), OBS, ACT)
    state = agent.init(jax.random.PRNGKey(8))
    assert set(state.critic_params["params"]) == {"main", "prior"}
    batch = make_batch()
    new, _ = jax.jit(agent.update)(state, batch)
    prior = state.critic_params["params"]["prior"]
    chex.assert_trees_all_equal(new.critic_params["params"]["prior"], prior)  # no gradient
    # Polyak of two equal values: equal up to rounding
    chex.assert_trees_all_close(new.target_critic_params["params"]["prior"], prior, rtol=1e-6)
    assert not np.allclose(jax.tree.leaves(new.critic_params["params"]["main"])[0],
                           jax.tree.leaves(state.critic_params["params"]["main"])[0])


# ------------------------------------------------------------------ under the seed machinery
# (BC, TD3-BC and IQL: tests/test_baselines.py)


@pytest.mark.parametrize("algo", SWEEP)
def test_update_runs_for_two_seeds_that_differ(algo):
    cfg = small_config(algo, num_members=2 if algo == "cql" else K, cql_num_actions=2,
                       pbrl_num_ood_actions=2)
    agent = make_agent(cfg, OBS, ACT)
    keys = seeds.seed_keys(0, 2)
    name = SWEEP[algo]
    state = seeds.init_seeds(agent, keys, **{name: np.array([0.5, 2.0], np.float32)})
    assert np.shape(state.step) == ()
    own = state.hparams if name == "beta" else state.hparams.own
    np.testing.assert_array_equal(np.asarray(getattr(own, name)), [0.5, 2.0])
    runner = seeds.SeedRunner(agent)
    state, data = runner.place(state, make_batch(seed=9, n=64))
    new, per_step = runner.chunk(state, data, 3, 4)
    assert int(new.step) == 3
    info = windows.reduce(per_step, 3)
    for metric in ("critic_loss", "q_mean", "q_abs_max", "target_mean", "actor_loss",
                   "alpha", "nonfinite"):
        chex.assert_shape(np.asarray(info[metric]), (2,))
        assert np.all(np.isfinite(info[metric])), metric
    assert np.all(np.asarray(info["nonfinite"]) == 0)
    for part in ("critic_params", "actor_params"):
        leaf = np.asarray(jax.tree.leaves(getattr(new, part))[0])
        assert not np.allclose(leaf[0], leaf[1]), part  # the two seeds differ
    diag = seeds.vmapped_diagnostics(agent)(new, make_batch(seed=10), keys)
    for metric in ("q_data_spread", "q_pi_spread", "ood_spread_gap", "q_data_mean"):
        chex.assert_shape(diag[metric], (2,))
    # The key alone makes two runs differ: seed 0's parameters and swept value in both
    # rows, each row with its own key (a constant key inside ``update`` would make the
    # two rows equal), and the same state twice gives the same numbers.
    same = jax.tree.map(lambda x: x[np.array([0, 0])], state.replace(step=None)).replace(
        step=state.step, key=state.key)
    a, _ = runner.chunk(same, data, 3, 4)
    a_again, _ = runner.chunk(same, data, 3, 4)
    chex.assert_trees_all_equal(a, a_again)
    for part in ("critic_params", "actor_params"):
        assert any(not np.allclose(x[0], x[1]) for x in
                   map(np.asarray, jax.tree.leaves(getattr(a, part)))), part
