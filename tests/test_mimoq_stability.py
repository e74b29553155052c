"""MIMO-Q's stability options and the diagnostics that show a runaway coming: LayerNorm in
the MIMO critic, the temperature bound, the likelihood term's two parts, the pessimism
ratio, and the loop's warning when Q leaves the bounds the rewards allow."""

from __future__ import annotations

import dataclasses
import json

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mimoq_jax import records
from mimoq_jax.algorithms import make_agent
from mimoq_jax.config import Config, preset_for
from mimoq_jax.data import open_dataset
from mimoq_jax.networks import MIMOCritic, action_log_prob, action_log_prob_parts
from mimoq_jax.run import RunFolder
from mimoq_jax.stats import royston_coefficient
from mimoq_jax.training import LoopOptions, train
from tests.conftest import Collect

K, B, OBS, ACT = 3, 8, 5, 2
TINY = Config(num_members=K, hidden_dims=(16, 16), actor_hidden_dims=(16, 16), batch_size=B)


def batch(seed: int = 0, rewards: float | None = None) -> dict:
    rng = np.random.default_rng(seed)
    out = {"observations": rng.normal(size=(B, OBS)), "next_observations": rng.normal(size=(B, OBS)),
           "actions": rng.uniform(-1, 1, (B, ACT)), "rewards": rng.normal(1.0, 0.5, B),
           "terminals": np.zeros(B)}
    if rewards is not None:
        out["rewards"] = np.full(B, rewards)
    return {k: jnp.asarray(v, jnp.float32) for k, v in out.items()}


def test_layer_norm_critic_normalises_each_members_hidden_rows():
    critic = MIMOCritic((16, 16), K, layer_norm=True)
    b = batch()
    obs = jnp.broadcast_to(b["observations"], (K, B, OBS))
    act = jnp.broadcast_to(b["actions"], (K, B, ACT))
    params = critic.init(jax.random.PRNGKey(0), obs, act)
    # One shared LayerNorm per hidden layer (scale and offset of the layer's width).
    assert sorted(k for k in params["params"] if k.startswith("LayerNorm")) == [
        "LayerNorm_0", "LayerNorm_1"]
    chex.assert_shape(params["params"]["LayerNorm_0"]["scale"], (16,))
    q = critic.apply(params, obs, act)
    chex.assert_shape(q, (K, B))
    # The arg-min path (one member per row) gives each row its member's value.
    idx = jnp.arange(B) % K
    picked = critic.apply(params, b["observations"], b["actions"], member_idx=idx)
    np.testing.assert_allclose(picked, q[idx, jnp.arange(B)], rtol=1e-5, atol=1e-6)
    # The hidden rows it emits are normalised: scaling the input of an all-ReLU net by 10
    # scales an un-normalised net's output ~10x, a normalised one's far less.
    plain = MIMOCritic((16, 16), K)
    p_plain = plain.init(jax.random.PRNGKey(0), obs, act)
    grow = lambda c, p: float(jnp.mean(jnp.abs(c.apply(p, 10 * obs, 10 * act)))
                              / jnp.mean(jnp.abs(c.apply(p, obs, act))))
    assert grow(critic, params) < 0.5 * grow(plain, p_plain)


def test_agent_builds_the_layer_norm_critic_only_when_asked():
    for flag in (False, True):
        agent = make_agent(dataclasses.replace(TINY, critic_layer_norm=flag), OBS, ACT)
        state = agent.init(jax.random.PRNGKey(0))
        assert ("LayerNorm_0" in state.critic_params["params"]) is flag


def test_likelihood_parts_add_up_and_only_the_gaussian_part_has_a_gradient():
    rng = np.random.default_rng(1)
    mean, log_std = (jnp.asarray(rng.normal(size=(B, ACT)), jnp.float32) for _ in range(2))
    actions = jnp.asarray(np.clip(rng.uniform(-1.2, 1.2, (B, ACT)), -1, 1), jnp.float32)
    gauss, jac = action_log_prob_parts(mean, log_std, actions, 1e-6)
    np.testing.assert_allclose(gauss + jac, action_log_prob(mean, log_std, actions, 1e-6),
                               rtol=1e-6)
    grad = jax.grad(lambda m: jnp.sum(action_log_prob_parts(m, log_std, actions)[1]))(mean)
    assert float(jnp.max(jnp.abs(grad))) == 0.0
    # A coordinate at the bound adds ~-log(2e-6) = 13.1 nats of Jacobian at eps = 1e-6.
    edge = jnp.ones((1, 1))
    _, j = action_log_prob_parts(jnp.zeros((1, 1)), jnp.zeros((1, 1)), edge, 1e-6)
    np.testing.assert_allclose(float(j[0]), -np.log(1 - (1 - 1e-6) ** 2), rtol=5e-3)  # float32


def test_actor_step_reports_the_two_parts_and_the_bound_holds_alpha():
    agent = make_agent(dataclasses.replace(TINY, init_alpha=0.9, alpha_max=1.0,
                                           alpha_lr=0.5, target_entropy_scale=-50.0), OBS, ACT)
    state = agent.init(jax.random.PRNGKey(0))
    b = batch()
    for i in range(5):  # an unreachable entropy target (+100 nats) pushes alpha up
        state, info = jax.jit(agent.actor_step)(state, b, jax.random.PRNGKey(i))
    np.testing.assert_allclose(float(info["log_likelihood_gauss"])
                               + float(info["log_likelihood_jacobian"]),
                               float(info["log_likelihood_data"]), rtol=1e-5)
    assert float(jnp.exp(state.log_alpha)) == pytest.approx(1.0, rel=1e-6)
    free = make_agent(dataclasses.replace(TINY, init_alpha=0.9, alpha_lr=0.5,
                                          target_entropy_scale=-50.0), OBS, ACT)
    s = free.init(jax.random.PRNGKey(0))
    for i in range(5):
        s, _ = jax.jit(free.actor_step)(s, b, jax.random.PRNGKey(i))
    assert float(jnp.exp(s.log_alpha)) > 1.5  # the same steps, unbounded


def test_squashed_mean_term_is_the_mse_to_tanh_mean_and_leaves_the_std_to_the_rest():
    """``bc_term="squashed_mean"``: the actor loss is ``alpha log pi(a~|s) - min_k Q +
    beta ||a - tanh(mean)||^2 / 2``, re-derived here from the same draw and the likelihood
    form's loss; the data term alone gives the log-std head no gradient at all, where the
    paper's likelihood does."""
    b = batch()
    b["actions"] = b["actions"].at[0].set(1.0)  # an action at the bound: weighs <= 2 / coord
    cfg = dataclasses.replace(TINY, bc_term="squashed_mean", beta=3.0, init_alpha=0.5)
    agent = make_agent(cfg, OBS, ACT)
    state = agent.init(jax.random.PRNGKey(0))
    key = jax.random.PRNGKey(7)
    _, info = jax.jit(agent.actor_step)(state, b, key)
    mean, log_std = agent.actor.apply(state.actor_params, b["observations"])
    bc = -0.5 * np.sum((np.asarray(b["actions"]) - np.tanh(np.asarray(mean))) ** 2, -1)
    assert bc.min() >= -2.0 * ACT
    np.testing.assert_allclose(float(info["bc_term"]), bc.mean(), rtol=1e-5)
    # The rest of the loss is the likelihood form's: the same draw, the same Q, alpha.
    paper = make_agent(dataclasses.replace(cfg, bc_term="likelihood"), OBS, ACT)
    _, p_info = jax.jit(paper.actor_step)(state, b, key)
    rest = float(p_info["actor_loss"]) + 3.0 * float(p_info["log_likelihood_data"])
    np.testing.assert_allclose(float(info["actor_loss"]), rest - 3.0 * bc.mean(),
                               rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(float(info["log_likelihood_data"]),
                               float(p_info["log_likelihood_data"]), rtol=1e-5)

    def data_term_grad(agent_):
        def term(actor_params):
            m, ls = agent_.actor.apply(actor_params, b["observations"])
            if agent_.config.bc_term == "squashed_mean":
                return jnp.mean(-0.5 * jnp.sum((b["actions"] - jnp.tanh(m)) ** 2, -1))
            return jnp.mean(action_log_prob(m, ls, b["actions"], agent_.config.action_clip_eps))
        return jax.grad(term)(state.actor_params)

    std_head = lambda g: g["params"][sorted(g["params"])[-1]]  # the log-std output layer
    assert float(jnp.max(jnp.abs(std_head(data_term_grad(agent))["kernel"]))) == 0.0
    assert float(jnp.max(jnp.abs(std_head(data_term_grad(paper))["kernel"]))) > 0.0
    with pytest.raises(ValueError, match="bc_term must be one of likelihood, squashed_mean"):
        dataclasses.replace(TINY, bc_term="mse").validate()


def test_alpha_max_below_the_initial_alpha_is_refused():
    with pytest.raises(ValueError, match="init_alpha 1.0 is above alpha_max 0.5"):
        dataclasses.replace(TINY, alpha_max=0.5).validate()
    with pytest.raises(ValueError, match="alpha_max must be >= 0"):
        dataclasses.replace(TINY, alpha_max=-1.0).validate()


def test_pessimism_is_royston_times_the_policy_spread_over_the_mean_reward():
    agent = make_agent(TINY, OBS, ACT)
    state = agent.init(jax.random.PRNGKey(0))
    diag = agent.diagnostics(state, batch(rewards=2.0), jax.random.PRNGKey(1))
    expected = royston_coefficient(K) * float(diag["q_pi_spread"])
    np.testing.assert_allclose(float(diag["pessimism"]), expected, rtol=1e-5)
    np.testing.assert_allclose(float(diag["pessimism_ratio"]), expected / 2.0, rtol=1e-5)


def test_q_bounds_and_the_margin():
    assert records.q_bounds(np.array([-1.0, 2.0, 5.0]), 0.99, 1000) == pytest.approx(
        (-100.0, 500.0))
    assert records.q_bounds(np.array([1.0, 2.0]), 1.0, 50) == (50.0, 100.0)
    # Where episodes end, one step's reward is a return: a positive r_min bounds Q by
    # itself, a negative r_max likewise; the other sides keep the 1 / (1 - gamma) scale.
    assert records.q_bounds(np.array([0.8, 5.0]), 0.99, 1000, terminates=True) == (
        pytest.approx(0.8), pytest.approx(500.0))
    assert records.q_bounds(np.array([-3.0, -1.0]), 0.99, 1000, terminates=True) == (
        pytest.approx(-300.0), pytest.approx(-1.0))
    assert records.q_bounds(np.array([-1.0, 5.0]), 0.99, 1000, terminates=True) == (
        pytest.approx(-100.0), pytest.approx(500.0))
    assert records.has_terminals({"terminals": np.array([0, 0, 1], bool)})
    assert not records.has_terminals({"terminals": np.zeros(3, bool)})
    out = records.q_out_of_bounds(np.array([-159.0, -161.0, 559.0, 561.0, np.nan]),
                                  (-100.0, 500.0))
    assert out.tolist() == [False, True, False, True, True]


def test_the_loop_records_the_bounds_and_warns_once_when_q_leaves_them(hopper_file, tmp_path):
    """Rewards of zero allow only Q = 0: the critic's first non-zero mean is outside."""
    dataset = open_dataset("hopper-random", path=hopper_file)
    data = dict(dataset.data, rewards=np.zeros_like(dataset.data["rewards"]))
    dataset = dataclasses.replace(dataset, data=data)
    agent = make_agent(dataclasses.replace(TINY, num_members=2, batch_size=32), 11, 3)
    opts = LoopOptions(seeds=1, steps=200, eval_every=200, eval_episodes=0,
                       record_every=50, chunk_steps=64, status_seconds=0.0)
    reporter = Collect()
    folder = RunFolder(tmp_path / "run")
    train(agent, dataset, [{}], opts, folder, reporter)
    config = json.loads(folder.config_path.read_text())
    assert config["q_bounds"] == [0.0, 0.0]
    trains = records.read_jsonl(folder.train_path)
    assert all("q_out_of_bounds" in r for r in trains) and any(
        r["q_out_of_bounds"] for r in trains)
    warnings = [m for m in reporter.messages if "outside [0, 0]" in m]
    assert len(warnings) == 1 and "the critic is running away" in warnings[0]
    assert any(s.q_out_of_bounds == 1 for s in reporter.statuses)


def test_recommended_preset_is_the_paper_form_plus_layer_norm_alpha_bound_and_the_mean():
    cfg = preset_for("mimoq", "medium-replay")
    assert cfg["critic_layer_norm"] and cfg["alpha_max"] == 1.0
    assert cfg["action_clip_eps"] == 0.01 and cfg["entropy_bonus"]
    assert cfg["bc_term"] == "squashed_mean" and cfg["beta_q_scaled"] and cfg["beta"] == 0.8
    earlier = preset_for("mimoq", "medium-replay", preset="paper_ln")
    assert not earlier["beta_q_scaled"] and earlier["beta"] == 1.0
    assert earlier.get("bc_term", "likelihood") == "likelihood"
    paper = preset_for("mimoq", "medium-replay", preset="paper")
    assert not paper.get("critic_layer_norm") and not paper.get("alpha_max")
