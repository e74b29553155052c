"""BC, TD3-BC and IQL (``mimoq_jax/algorithms/{bc,td3_bc,iql}.py``) and the data transforms
they own (``mimoq_jax/data/transforms.py``).

Each agent's update is checked against a plain re-derivation of its losses written here
from the papers' equations (NumPy forward passes of the tiny nets, loops over members),
with target networks that differ from the online ones, and against one hand-written Adam
step on the gradient of that re-derived loss. Tiny shapes (one hidden layer of 16, batch
8, two critics) so each jitted update compiles in about a second.
"""

from __future__ import annotations

import dataclasses
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.train_report import status_line
from mimoq_jax import records, seeds, windows
from mimoq_jax.algorithms import BC, IQL, TD3BC, make_agent
from mimoq_jax.algorithms import iql as iql_lib
from mimoq_jax.algorithms import td3_bc as td3_lib
from mimoq_jax.config import LR_DECAY_ALGOS, PRESETS, Config, preset_for, preset_reason
from mimoq_jax.data import open_dataset
from mimoq_jax.data.transforms import DataStats, data_stats
from mimoq_jax.errors import UserError
from mimoq_jax.run import RunFolder
from mimoq_jax.training import LoopOptions, Reporter, Status, train
from tests.random_data import as_batch, random_transitions

OBS, ACT, B, K = 5, 2, 8, 2
TINY = dict(hidden_dims=(16,), actor_hidden_dims=(16,), batch_size=B, num_members=K)
NEW = ("bc", "td3_bc", "iql")
GAMMA, TAU = 0.99, 5e-3


def config(algo: str, **overrides) -> Config:
    """The algorithm's published settings on 'medium', shrunk to test size."""
    cfg = dataclasses.replace(Config(algo=algo), **preset_for(algo, "medium"))
    return dataclasses.replace(cfg, **{**TINY, **overrides})


def episodes(seed: int = 0, n: int = 96) -> dict[str, np.ndarray]:
    """A host transition dict: observations off-centre (so normalising matters), episodes
    ending at terminals and at time-outs."""
    return random_transitions(n, OBS, ACT, seed, obs_loc=3.0, obs_scale=2.0,
                              action_bound=0.95, reward_loc=1.0, terminal_every=13,
                              timeout_every=20)


def on_device(data: dict) -> dict[str, jax.Array]:
    return as_batch(data)


def batch_of(data: dict, seed: int) -> dict[str, jax.Array]:
    rows = np.random.default_rng(100 + seed).choice(data["rewards"].shape[0], B, replace=False)
    return as_batch(data, rows)


def host(tree):
    return jax.tree.map(lambda x: np.asarray(x, np.float64), tree)


def perturbed(tree, seed: int, scale: float = 0.1):
    """``tree`` plus noise: target networks that are not the online ones."""
    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda x: jnp.asarray(x + scale * rng.normal(size=x.shape), x.dtype),
                        tree)


def trees_equal(a, b) -> bool:
    return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def warm(agent, data: dict, steps: int = 3):
    """``(state after steps updates, the jitted update)``: non-trivial parameters and Adam
    moments, and the one compiled update the test goes on with."""
    update, state = jax.jit(agent.update), agent.init(jax.random.PRNGKey(7))
    for i in range(steps):
        state, _ = update(state, batch_of(data, 50 + i))
    return state, update


def grad(loss):
    """The gradient of a re-derived loss ``loss(params, jnp)``, compiled once."""
    return jax.jit(jax.grad(lambda p: loss(p, jnp)))


# ------------------------------------------------------------------ plain references
def ref_norm(data: dict) -> tuple[np.ndarray, np.ndarray]:
    """TD3-BC's state statistics: mean and std + 1e-3 of the dataset's observations."""
    obs = np.asarray(data["observations"], np.float64)
    return obs.mean(axis=0), obs.std(axis=0) + 1e-3


def ref_reward_scale(data: dict) -> float:
    """1000 / (max - min episode return), the episodes found by walking the rows."""
    returns, ret = [], 0.0
    for r, term, out in zip(data["rewards"], data["terminals"], data["timeouts"]):
        ret += float(r)
        if term or out:
            returns.append(ret)
            ret = 0.0
    if ret != 0.0:  # the file's unfinished last episode
        returns.append(ret)
    return 1000.0 / (max(returns) - min(returns))


def normalised(batch: dict, data: dict, states: bool = True, scale: float | None = None
               ) -> dict[str, np.ndarray]:
    out = {k: np.asarray(v, np.float64) for k, v in batch.items()}
    if states:
        mean, std = ref_norm(data)
        out["observations"] = (out["observations"] - mean) / std
        out["next_observations"] = (out["next_observations"] - mean) / std
    if scale is not None:
        out["rewards"] = out["rewards"] * scale
    return out


def ref_hidden(p: dict, x, xp):
    """The one ReLU hidden layer every tiny net here has (``Dense_0``)."""
    return xp.maximum(x @ p["Dense_0"]["kernel"] + p["Dense_0"]["bias"], 0.0)


def ref_q(params, obs, act, xp=np):
    """K dense Q-nets, member by member: ``(K, B)``."""
    p = params["params"]["Vmap_QNet_0"]
    x = xp.concatenate([obs, act], axis=-1)
    heads = []
    for k in range(K):
        h = xp.maximum(x @ p["Dense_0"]["kernel"][k] + p["Dense_0"]["bias"][k], 0.0)
        heads.append((h @ p["Dense_1"]["kernel"][k] + p["Dense_1"]["bias"][k])[:, 0])
    return xp.stack(heads)


def ref_value(params, obs, xp=np):
    p = params["params"]["_QNet_0"]
    return (ref_hidden(p, obs, xp) @ p["Dense_1"]["kernel"] + p["Dense_1"]["bias"])[:, 0]


def ref_deterministic_actor(params, obs, xp=np):
    p = params["params"]
    return xp.tanh(ref_hidden(p, obs, xp) @ p["Dense_1"]["kernel"] + p["Dense_1"]["bias"])


def ref_iql_policy(params, obs, xp=np):
    """(tanh mean, log std) of IQL's Gaussian policy."""
    p = params["params"]
    mean = xp.tanh(ref_hidden(p, obs, xp) @ p["Dense_1"]["kernel"] + p["Dense_1"]["bias"])
    return mean, xp.clip(p["log_std"], -5.0, 2.0) * xp.ones_like(mean)


def ref_normal_log_prob(x, mean, log_std, xp=np):
    z = (x - mean) / xp.exp(log_std)
    return xp.sum(-0.5 * z**2 - log_std - 0.5 * math.log(2 * math.pi), axis=-1)


def ref_adam(params, grads, opt_state, lr_factor: float = 1.0):
    """One Adam step (b1 0.9, b2 0.999, eps 1e-8) from the moments in ``opt_state``, with
    its learning rate times ``lr_factor``."""
    adam_state = opt_state.inner_state[0]
    lr = float(opt_state.hyperparams["learning_rate"]) * lr_factor
    t = int(adam_state.count) + 1

    def one(p, g, m, v):
        m = 0.9 * np.asarray(m, np.float64) + 0.1 * g
        v = 0.999 * np.asarray(v, np.float64) + 0.001 * g**2
        return p - lr * (m / (1 - 0.9**t)) / (np.sqrt(v / (1 - 0.999**t)) + 1e-8)

    return jax.tree.map(one, host(params), host(grads), adam_state.mu, adam_state.nu)


def ref_polyak(online, target):
    return jax.tree.map(lambda o, t: TAU * o + (1 - TAU) * t, host(online), host(target))


def assert_step(got, want) -> None:
    chex.assert_trees_all_close(host(got), want, rtol=2e-4, atol=2e-6)


# ------------------------------------------------------------------ BC
def ref_bc_loss(params, obs, act, xp=np):
    """``mean over rows and action dims of (pi(s) - a)^2``, pi deterministic."""
    pi = ref_deterministic_actor(params, obs, xp)
    b, a = act.shape
    return sum((pi[i, j] - act[i, j]) ** 2 for i in range(b) for j in range(a)) / (b * a)


def test_bc_loss_and_step_match_a_plain_derivation():
    data = episodes()
    agent = make_agent(config("bc", actor_lr=1e-2), OBS, ACT, data)
    assert isinstance(agent, BC) and agent.config.normalize_states
    state, update = warm(agent, data)
    batch = batch_of(data, 0)
    new, info = update(state, batch)
    ref = normalised(batch, data)
    loss = lambda p, xp: ref_bc_loss(p, ref["observations"], ref["actions"], xp)
    np.testing.assert_allclose(info["actor_loss"], loss(host(state.actor_params), np),
                               rtol=1e-5)
    grads = grad(loss)(state.actor_params)
    assert_step(new.actor_params, ref_adam(state.actor_params, grads, state.actor_opt_state))
    assert int(new.step) == int(state.step) + 1 and float(info["policy_updated"]) == 1.0
    # no critic: no critic metric is reported at all
    assert set(info) == {"actor_loss", "policy_updated"}
    diag = jax.jit(agent.diagnostics)(new, batch, jax.random.PRNGKey(0))
    np.testing.assert_allclose(diag["action_mse"], loss(host(new.actor_params), np), rtol=1e-5)


# ------------------------------------------------------------------ TD3-BC
def test_td3_bc_smoothing_and_actor_loss_match_loops():
    rng = np.random.default_rng(1)
    next_a, noise = rng.uniform(-1, 1, (6, 3)), rng.normal(size=(6, 3)) * 4
    got = td3_lib.smoothed_target_action(jnp.asarray(next_a), jnp.asarray(noise), 0.2, 0.5)
    want = [[min(max(next_a[i, j] + min(max(0.2 * noise[i, j], -0.5), 0.5), -1), 1)
             for j in range(3)] for i in range(6)]
    np.testing.assert_allclose(got, want, rtol=1e-6)
    q, pi, a = rng.normal(size=6), rng.uniform(-1, 1, (6, 3)), rng.uniform(-1, 1, (6, 3))
    loss, lmbda, bc = td3_lib.actor_loss(jnp.asarray(q), jnp.asarray(pi), jnp.asarray(a), 2.5)
    lam = 2.5 / (sum(abs(x) for x in q) / 6)
    mse = sum((pi[i, j] - a[i, j]) ** 2 for i in range(6) for j in range(3)) / 18
    np.testing.assert_allclose([loss, lmbda, bc], [-lam * q.mean() + mse, lam, mse], rtol=1e-5)
    # lambda carries no gradient: d loss / d q = -lambda / B exactly
    dq = jax.grad(lambda q_: td3_lib.actor_loss(q_, jnp.asarray(pi), jnp.asarray(a), 2.5)[0])(
        jnp.asarray(q, jnp.float32))
    np.testing.assert_allclose(dq, np.full(6, -lam / 6), rtol=1e-5)


def test_td3_bc_update_matches_a_plain_derivation():
    data = episodes()
    agent = make_agent(config("td3_bc", actor_lr=1e-2, critic_lr=1e-2), OBS, ACT, data)
    assert isinstance(agent, TD3BC)
    state, update = warm(agent, data)  # step 3: this update runs the actor ((3 + 1) % 2 == 0)
    state = state.replace(target_actor_params=perturbed(state.target_actor_params, 1),
                          target_critic_params=perturbed(state.target_critic_params, 2))
    batch = batch_of(data, 1)
    new, info = update(state, batch)
    assert float(info["policy_updated"]) == 1.0
    ref = normalised(batch, data)
    obs, act = ref["observations"], ref["actions"]

    # critic: clipped double-Q target with target policy smoothing, from the target nets
    noise = np.asarray(jax.random.normal(jax.random.split(state.key)[1], (B, ACT)), np.float64)
    next_a = ref_deterministic_actor(host(state.target_actor_params), ref["next_observations"])
    smoothed = np.clip(next_a + np.clip(0.2 * noise, -0.5, 0.5), -1, 1)
    next_q = ref_q(host(state.target_critic_params), ref["next_observations"], smoothed)
    y = ref["rewards"] + GAMMA * (1 - ref["terminals"]) * next_q.min(axis=0)
    critic_loss = lambda p, xp: sum(xp.mean((ref_q(p, obs, act, xp)[k] - y) ** 2)
                                    for k in range(K))
    q = ref_q(host(state.critic_params), obs, act)
    np.testing.assert_allclose([info["critic_loss"], info["target_mean"], info["q_mean"]],
                               [critic_loss(host(state.critic_params), np), y.mean(), q.mean()],
                               rtol=1e-5)
    grads = grad(critic_loss)(state.critic_params)
    assert_step(new.critic_params, ref_adam(state.critic_params, grads, state.critic_opt_state))

    # actor: -lambda Q_1(s, pi(s)) + MSE to the data, on the critic after this update's step
    critic = host(new.critic_params)
    pi = ref_deterministic_actor(host(state.actor_params), obs)
    q1 = ref_q(critic, obs, pi)[0]
    lam = 2.5 / np.mean(np.abs(q1))
    actor_loss = lambda p, xp: (-lam * xp.mean(ref_q(critic, obs, ref_deterministic_actor(
        p, obs, xp), xp)[0]) + xp.mean((ref_deterministic_actor(p, obs, xp) - act) ** 2))
    np.testing.assert_allclose(
        [info["actor_loss"], info["td3bc_lambda"], info["td3bc_bc_loss"], info["td3bc_q_pi"]],
        [actor_loss(host(state.actor_params), np), lam, np.mean((pi - act) ** 2), q1.mean()],
        rtol=1e-5)
    grads = grad(actor_loss)(state.actor_params)
    assert_step(new.actor_params, ref_adam(state.actor_params, grads, state.actor_opt_state))

    # both targets move by Polyak towards the new online nets
    assert_step(new.target_actor_params,
                ref_polyak(new.actor_params, state.target_actor_params))
    assert_step(new.target_critic_params,
                ref_polyak(new.critic_params, state.target_critic_params))


@pytest.mark.parametrize("freq", [2, 3])
def test_td3_bc_actor_and_targets_move_only_every_policy_freq_updates(freq):
    data = episodes()
    agent = make_agent(config("td3_bc", policy_freq=freq), OBS, ACT, data)
    state, update = agent.init(jax.random.PRNGKey(0)), jax.jit(agent.update)
    ran = []
    for i in range(2 * freq):
        new, info = update(state, batch_of(data, i))
        ran.append(float(info["policy_updated"]))
        moved = not trees_equal(new.actor_params, state.actor_params)
        for part in ("actor_opt_state", "target_actor_params", "target_critic_params"):
            assert trees_equal(getattr(new, part), getattr(state, part)) != moved, (i, part)
        assert not trees_equal(new.critic_params, state.critic_params)  # every update
        assert moved == bool(ran[-1])
        state = new
    # as the authors' code: the counter is incremented first, so the freq-th update is first
    assert ran == [float((i + 1) % freq == 0) for i in range(2 * freq)]


def test_td3_bc_actor_metrics_average_over_actor_steps_only():
    data = episodes()
    agent = make_agent(config("td3_bc"), OBS, ACT, data)
    state = jax.eval_shape(agent.init, jax.random.PRNGKey(3))
    _, actor_metrics = jax.eval_shape(agent.actor_step, state, batch_of(data, 0))
    assert set(actor_metrics) <= set(windows.ACTOR_METRICS)
    state, update = agent.init(jax.random.PRNGKey(3)), jax.jit(agent.update)
    per_step = []
    for i in range(4):
        state, info = update(state, batch_of(data, i))
        per_step.append(info)
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *per_step)
    actor_steps = [m for m in per_step if float(m["policy_updated"]) == 1.0]
    assert len(actor_steps) == 2
    # the reduction of every record, over a window of these steps (rows first)
    reduced = windows.reduce({k: np.asarray(v)[None] for k, v in stacked.items()}, 4)
    for name in ("td3bc_lambda", "actor_loss", "td3bc_bc_loss", "td3bc_q_pi"):
        np.testing.assert_allclose(reduced[name][0],
                                   np.mean([float(m[name]) for m in actor_steps]), rtol=1e-5)
    np.testing.assert_allclose(reduced["critic_loss"][0],
                               np.mean([float(m["critic_loss"]) for m in per_step]), rtol=1e-5)


# ------------------------------------------------------------------ IQL
def test_iql_expectile_loss_and_weights_match_loops():
    diff = np.array([-2.0, -0.5, 0.0, 0.3, 1.5, 4.0])
    got = iql_lib.expectile_loss(jnp.asarray(diff), 0.7)
    want = [(0.7 if u > 0 else 0.3) * u * u for u in diff]
    np.testing.assert_allclose(got, want, rtol=1e-6)
    weights = iql_lib.advantage_weights(jnp.asarray(diff), 3.0, 100.0)
    np.testing.assert_allclose(weights, [min(math.exp(3.0 * u), 100.0) for u in diff],
                               rtol=1e-5)
    assert float(weights[-1]) == 100.0  # exp(12) clipped


def test_iql_update_matches_a_plain_derivation():
    data = episodes()
    decay = 8  # a short cosine horizon, so this update's learning-rate factor is < 1
    agent = make_agent(config("iql", actor_lr=1e-2, critic_lr=1e-2, lr_decay_steps=decay),
                       OBS, ACT, data)
    assert isinstance(agent, IQL) and agent.config.normalize_rewards
    assert not agent.config.normalize_states
    state, update = warm(agent, data)
    state = state.replace(target_critic_params=perturbed(state.target_critic_params, 3))
    batch = batch_of(data, 2)
    new, info = update(state, batch)
    ref = normalised(batch, data, states=False, scale=ref_reward_scale(data))
    obs, act = ref["observations"], ref["actions"]
    q_target = ref_q(host(state.target_critic_params), obs, act).min(axis=0)

    # V: expectile regression to the min of the target Qs
    def value_loss(p, xp):
        diff = q_target - ref_value(p, obs, xp)
        return xp.mean(xp.where(diff > 0, 0.7, 0.3) * diff**2)

    np.testing.assert_allclose(info["value_loss"], value_loss(host(state.value_params), np),
                               rtol=1e-5)
    grads = grad(value_loss)(state.value_params)
    assert_step(new.value_params, ref_adam(state.value_params, grads, state.value_opt_state))

    # actor: advantage-weighted log-likelihood with the updated V, cosine-decayed lr
    v_new = ref_value(host(new.value_params), obs)
    weights = np.minimum(np.exp(3.0 * (q_target - v_new)), 100.0)

    def actor_loss(p, xp):
        mean, log_std = ref_iql_policy(p, obs, xp)
        return -xp.mean(weights * ref_normal_log_prob(act, mean, log_std, xp))

    np.testing.assert_allclose(
        [info["actor_loss"], info["iql_weight_mean"], info["iql_advantage"]],
        [actor_loss(host(state.actor_params), np), weights.mean(), (q_target - v_new).mean()],
        rtol=1e-5)
    factor = 0.5 * (1 + math.cos(math.pi * int(state.step) / decay))
    np.testing.assert_allclose(info["actor_lr"], 1e-2 * factor, rtol=1e-5)
    grads = grad(actor_loss)(state.actor_params)
    assert_step(new.actor_params,
                ref_adam(state.actor_params, grads, state.actor_opt_state[0], factor))

    # Q: every head to r + gamma (1 - d) V(s') with the updated V; rewards scaled
    y = ref["rewards"] + GAMMA * (1 - ref["terminals"]) * ref_value(
        host(new.value_params), ref["next_observations"])
    critic_loss = lambda p, xp: sum(xp.mean((ref_q(p, obs, act, xp)[k] - y) ** 2)
                                    for k in range(K))
    np.testing.assert_allclose([info["critic_loss"], info["target_mean"]],
                               [critic_loss(host(state.critic_params), np), y.mean()],
                               rtol=1e-5)
    grads = grad(critic_loss)(state.critic_params)
    assert_step(new.critic_params, ref_adam(state.critic_params, grads, state.critic_opt_state))
    assert_step(new.target_critic_params,
                ref_polyak(new.critic_params, state.target_critic_params))


def test_iql_actor_learning_rate_reaches_zero_at_the_horizon():
    data = episodes()
    agent = make_agent(config("iql", lr_decay_steps=4), OBS, ACT, data)
    state, update = warm(agent, data, 4)
    new, info = update(state, batch_of(data, 0))
    assert float(info["actor_lr"]) == 0.0
    assert trees_equal(new.actor_params, state.actor_params)  # no actor step past T
    assert not trees_equal(new.critic_params, state.critic_params)
    assert "iql" in LR_DECAY_ALGOS  # the program sets lr_decay_steps to --steps


# ------------------------------------------------------------------ all three
SWEPT = {"bc": ("actor_lr", [1e-3, 3e-4]), "td3_bc": ("td3bc_alpha", [1.0, 2.5]),
         "iql": ("iql_temperature", [1.0, 3.0])}


@pytest.mark.parametrize("algo", NEW)
def test_seeds_differ_only_through_their_key(algo):
    data = episodes()
    agent = make_agent(config(algo), OBS, ACT, data)
    keys = seeds.seed_keys(0, 2)
    name, values = SWEPT[algo]
    assert name in agent.sweepable()
    state = seeds.init_seeds(agent, keys, **{name: np.asarray(values, np.float32)})
    assert np.shape(state.step) == () and state.step.dtype == jnp.int32
    swept = (state.actor_opt_state.hyperparams["learning_rate"] if name == "actor_lr"
             else getattr(state.hparams, name))
    np.testing.assert_allclose(swept, values, rtol=1e-6)
    runner = seeds.SeedRunner(agent, "per_seed")
    state, placed = runner.place(state, on_device(data))
    first, per_step = runner.chunk(state, placed, 3, 3)
    again, _ = runner.chunk(state, placed, 3, 3)
    chex.assert_trees_all_equal(first, again)  # the same seeds: the same numbers
    assert int(first.step) == 3
    leaf = np.asarray(jax.tree.leaves(first.actor_params)[0])
    assert not np.allclose(leaf[0], leaf[1])  # two seeds: two agents
    # a row is what its own key and value give, whichever row it is and whatever is beside
    # it: row 1 again, now as row 0 of a run of two copies of it
    rows = np.array([1, 1])
    twice = jax.tree.map(lambda x: x[rows], state.replace(step=None)).replace(step=state.step)
    twice, _ = runner.chunk(twice, placed, 3, 3)
    chex.assert_trees_all_equal(seeds.unstack(first, 1), seeds.unstack(twice, 0))
    info = windows.reduce(per_step, 3)
    for metric, value in info.items():
        chex.assert_shape(np.asarray(value), (2,))
        assert np.all(np.isfinite(value)), metric
    assert np.all(info["nonfinite"] == 0)
    diag = seeds.vmapped_diagnostics(agent)(first, batch_of(data, 0), keys)
    for metric, value in diag.items():
        assert np.asarray(value).shape[0] == 2 and np.all(np.isfinite(value)), metric


REF_ACTION = {"bc": ref_deterministic_actor, "td3_bc": ref_deterministic_actor,
              "iql": lambda p, o: ref_iql_policy(p, o)[0]}


@pytest.mark.parametrize("algo", NEW)
def test_act_normalises_raw_observations(algo):
    data = episodes()
    agent = make_agent(config(algo, normalize_states=True), OBS, ACT, data)
    params = agent.init(jax.random.PRNGKey(7)).actor_params
    obs = np.random.default_rng(5).normal(3.0, 2.0, (4, OBS))
    mean, std = ref_norm(data)
    got = np.asarray(jax.jit(agent.act)(params, jnp.asarray(obs, jnp.float32)))
    chex.assert_shape(got, (4, ACT))
    np.testing.assert_allclose(got, REF_ACTION[algo](host(params), (obs - mean) / std),
                               rtol=1e-4, atol=1e-6)
    assert not np.allclose(got, REF_ACTION[algo](host(params), obs), atol=1e-4)
    # the loop's vmapped act: (S, E, o) -> (S, E, a)
    stacked = jax.tree.map(lambda x: x[None], params)
    batched = seeds.vmapped_act(agent)(stacked, jnp.asarray(obs[None], jnp.float32))
    chex.assert_shape(batched, (1, 4, ACT))
    np.testing.assert_allclose(batched[0], got, rtol=1e-5, atol=1e-6)


def test_act_with_a_key():
    data = episodes()
    obs = jnp.asarray(episodes(1)["observations"][:4], jnp.float32)
    for algo in ("bc", "td3_bc"):  # deterministic policies: the key changes nothing
        agent = make_agent(config(algo), OBS, ACT, data)
        p = agent.init(jax.random.PRNGKey(0)).actor_params
        chex.assert_trees_all_equal(agent.act(p, obs, jax.random.PRNGKey(1)), agent.act(p, obs))
    iql = make_agent(config("iql"), OBS, ACT, data)
    p = iql.init(jax.random.PRNGKey(0)).actor_params
    sample = iql.act(p, obs, jax.random.PRNGKey(1))
    assert not np.allclose(sample, iql.act(p, obs)) and np.all(np.abs(sample) <= 1.0)


# ------------------------------------------------------------------ the transforms
def test_data_stats_are_the_datasets_numbers():
    data = episodes()
    stats = data_stats(data, normalize_states=True, normalize_rewards=True)
    mean, std = ref_norm(data)
    np.testing.assert_allclose(stats.obs_mean, mean, rtol=1e-6)
    np.testing.assert_allclose(stats.obs_std, std, rtol=1e-6)
    np.testing.assert_allclose(stats.reward_scale, ref_reward_scale(data), rtol=1e-9)
    hash(stats)  # static: an agent holding it stays a hashable jit argument
    off = data_stats(data, False, False)
    batch = batch_of(data, 0)
    assert off == DataStats() and off.transform_batch(batch) is batch
    with pytest.raises(ValueError, match="data="):
        data_stats(None, True, False)
    flat = {**data, "terminals": np.zeros(96), "timeouts": np.zeros(96)}  # one episode
    with pytest.raises(UserError, match="normalize_rewards"):
        data_stats(flat, False, True)


@pytest.mark.parametrize("algo", ["mimoq", "sac_n", "edac", "cql", "pbrl"])
def test_transforms_off_leave_the_mimoq_family_bit_identical(algo):
    # The same program, op for op, as an agent that never saw the data.
    data = episodes()
    cfg = dataclasses.replace(config(algo), cql_num_actions=2, pbrl_num_ood_actions=2,
                              normalize_states=False, normalize_rewards=False)  # CQL's on
    plain, given = make_agent(cfg, OBS, ACT), make_agent(cfg, OBS, ACT, data)
    key, batch = jax.random.PRNGKey(1), batch_of(data, 0)
    state = jax.eval_shape(plain.init, key)
    for fn in ("update", "diagnostics", "act"):
        args = {"update": (state, batch), "diagnostics": (state, batch, key),
                "act": (state.actor_params, batch["observations"])}[fn]
        assert (str(jax.make_jaxpr(getattr(plain, fn))(*args))
                == str(jax.make_jaxpr(getattr(given, fn))(*args))), fn


@pytest.mark.parametrize("algo", ["sac_n", "cql"])
def test_reward_scaling_reaches_a_mimoq_family_agent(algo):
    # With normalize_rewards on, a SAC-family agent's update is, op for op, its plain
    # update of the batch whose rewards were scaled by hand.
    data = episodes()
    cfg = dataclasses.replace(config(algo), cql_num_actions=2, normalize_states=False,
                              normalize_rewards=False)  # CQL's preset normalises states
    scaled = make_agent(dataclasses.replace(cfg, normalize_rewards=True), OBS, ACT, data)
    plain = make_agent(cfg, OBS, ACT)
    scale = scaled.stats.reward_scale  # the dataset's (test_data_stats_are_...)
    np.testing.assert_allclose(scale, ref_reward_scale(data), rtol=1e-9)
    by_hand = lambda s, b: plain.update(s, {**b, "rewards": b["rewards"] * jnp.float32(scale)})
    state, batch = jax.eval_shape(plain.init, jax.random.PRNGKey(0)), batch_of(data, 0)
    assert str(jax.make_jaxpr(scaled.update)(state, batch)) == str(
        jax.make_jaxpr(by_hand)(state, batch))
    assert str(jax.make_jaxpr(scaled.update)(state, batch)) != str(
        jax.make_jaxpr(plain.update)(state, batch))


# ------------------------------------------------------------------ config, readers, loop
@pytest.mark.parametrize("overrides, field", [
    ({"td3bc_alpha": -1.0}, "td3bc_alpha"), ({"policy_noise": -0.1}, "policy_noise"),
    ({"noise_clip": -0.1}, "noise_clip"), ({"iql_expectile": 1.0}, "iql_expectile"),
    ({"iql_temperature": -1.0}, "iql_temperature"), ({"iql_max_weight": 0.0}, "iql_max_weight"),
    ({"lr_decay_steps": 0}, "lr_decay_steps"),
])
def test_config_refuses(overrides, field):
    with pytest.raises(ValueError, match=field):
        Config(**overrides).validate()


def test_presets_are_the_published_settings():
    td3 = preset_for("td3_bc", "medium", "hopper")
    assert (td3["td3bc_alpha"], td3["policy_noise"], td3["noise_clip"], td3["policy_freq"],
            td3["tau"], td3["num_members"], td3["normalize_states"]) == (
        2.5, 0.2, 0.5, 2, 5e-3, 2, True)
    iql = preset_for("iql", "medium-replay", "walker2d")
    assert (iql["iql_expectile"], iql["iql_temperature"], iql["iql_max_weight"],
            iql["normalize_rewards"], iql["normalize_states"]) == (0.7, 3.0, 100.0, True, False)
    assert preset_for("bc", "expert")["normalize_states"]
    assert "Fujimoto" in preset_reason("td3_bc", "medium")
    assert "Kostrikov" in preset_reason("iql", "expert")
    assert "behaviour cloning" in preset_reason("bc", "random")
    assert all("reason" in e for a in NEW for e in PRESETS[a].values())


def test_the_loop_readers_take_an_agent_without_a_critic():
    div, newly = records.update_divergence(records.Divergence.none(2),
                                           {"nonfinite": np.array([0.0, 1.0])}, 10.0, 5)
    assert newly.tolist() == [False, True]
    line = status_line(Status(step=5, steps=10, updates_per_s=100.0, rows=2, critic_loss=None,
                              q_mean=None, q_spread=None, q_pi_spread=None, alpha=None,
                              score=(1.0, 0.5, 2), eta_seconds=1.0, diverged=0))
    assert "critic" not in line and "alpha" not in line and "spread" not in line
    assert line.startswith("step 5/10 | 100 upd/s x 2 | score 1.0 ± 0.5")


class Collect(Reporter):
    def __init__(self):
        self.statuses = []

    def status(self, s):
        self.statuses.append(s)


@pytest.mark.parametrize("algo", ["bc"])  # no critic at all (td3_bc's windows: above)
def test_the_training_loop_runs_each_with_only_its_own_metrics(algo, hopper_file, tmp_path):
    dataset = open_dataset("hopper-random", path=hopper_file)
    cfg = dataclasses.replace(config(algo), batch_size=32, lr_decay_steps=64)
    agent = make_agent(cfg, 11, 3, dataset.data)
    opts = LoopOptions(seeds=2, steps=64, eval_every=64, eval_episodes=1,
                       max_episode_steps=20, chunk_steps=32, status_seconds=0.0)
    reporter = Collect()
    summary = train(agent, dataset, [{}], opts, RunFolder(tmp_path / "run"), reporter)
    assert summary["step"] == 64 and all(np.isfinite(summary["runs"][0]["scores"]))
    rec = records.read_jsonl(RunFolder(tmp_path / "run").eval_path)[-1]
    train_keys = {k[len("train/"):] for k in rec if k.startswith("train/")}
    assert "alpha" not in train_keys and "nonfinite" in train_keys
    assert ("critic_loss" in train_keys) == (algo != "bc")
    for key in train_keys:
        assert rec[f"train/{key}"] is not None and np.all(np.isfinite(rec[f"train/{key}"])), key
    last = reporter.statuses[-1]
    assert last.alpha is None and (last.critic_loss is None) == (algo == "bc")
