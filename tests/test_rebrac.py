"""ReBRAC (``mimoq_jax/algorithms/rebrac.py``), the dataset's next actions its batches carry
(``mimoq_jax.data.replay.next_actions``) and the LayerNorm critic it trains.

One update is re-derived here in plain NumPy from the paper's equations (tiny nets written
out as matrix products with the LayerNorm spelled out, a loop over members), from a state
whose target networks are pushed away from the online ones, and compared with the agent's
update, down to one hand-written Adam step on the gradient of the re-derived losses and the
Polyak step. Tiny shapes (one hidden layer of 16, batch 8, two critics).
"""

from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mimoq_jax import records, seeds, windows
from mimoq_jax.algorithms import BASELINES, ReBRAC, make_agent, sweepable
from mimoq_jax.algorithms import rebrac as rebrac_lib
from mimoq_jax.config import PRESETS, Config, preset_for, preset_reason
from mimoq_jax.data import open_dataset
from mimoq_jax.data.replay import (BATCH_KEYS, NEXT_ACTIONS, agent_batch_keys, next_actions,
                                   to_device)
from mimoq_jax.networks import EnsembleCritic, tile_members
from mimoq_jax.run import RunFolder
from mimoq_jax.training import LoopOptions, train
from tests.conftest import Collect
# The same plain Adam, Polyak and tolerance as the TD3-BC reference step (TAU 5e-3 both).
from tests.test_baselines import assert_step, host, ref_adam, ref_polyak

OBS, ACT, B, K = 5, 2, 8, 2
TINY = dict(hidden_dims=(16,), actor_hidden_dims=(16,), batch_size=B, num_members=K)
GAMMA, TAU, LN_EPS = 0.99, 5e-3, 1e-6
BETA_1, BETA_2 = 0.3, 0.7  # larger than any preset's, so both penalties weigh in


def config(**overrides) -> Config:
    """ReBRAC's published settings on hopper-medium, shrunk to test size."""
    cfg = dataclasses.replace(Config(algo="rebrac"), **preset_for("rebrac", "medium", "hopper"))
    return dataclasses.replace(cfg, **{**TINY, **overrides})


def episodes(seed: int = 0, n: int = 96) -> dict[str, np.ndarray]:
    """A host transition dict stored episode by episode (``next_observations[j] =
    observations[j + 1]`` inside an episode), episodes ending at terminals and time-outs,
    and one row whose successor was not stored (the continuity breaks there)."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(3.0, 2.0, (n + 1, OBS))
    terminals = (np.arange(n) % 13 == 12).astype(float)
    timeouts = ((np.arange(n) % 20 == 19) & (terminals == 0)).astype(float)
    nxt = obs[1:].copy()
    ends = (terminals + timeouts) > 0
    nxt[ends] = rng.normal(3.0, 2.0, (int(ends.sum()), OBS))  # an episode's last s'
    nxt[30] += 1.0  # row 31 does not continue row 30
    return {"observations": obs[:n], "actions": rng.uniform(-0.95, 0.95, (n, ACT)),
            "rewards": rng.normal(1.0, 1.0, n), "next_observations": nxt,
            "terminals": terminals, "timeouts": timeouts}


def ref_next_actions(data: dict) -> np.ndarray:
    """The rule, row by row: the next row's action where it continues this row's episode,
    else this row's own."""
    n = data["rewards"].shape[0]
    out = []
    for j in range(n):
        continues = (j + 1 < n and not data["terminals"][j] and not data["timeouts"][j]
                     and all(data["observations"][j + 1] == data["next_observations"][j]))
        out.append(data["actions"][j + 1] if continues else data["actions"][j])
    return np.asarray(out, np.float32)


def batch_of(placed: dict, seed: int) -> dict[str, jax.Array]:
    rows = np.random.default_rng(100 + seed).choice(placed["rewards"].shape[0], B,
                                                    replace=False)
    return {k: v[rows] for k, v in placed.items()}


def perturbed(tree, seed: int, scale: float = 0.1):
    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda x: jnp.asarray(x + scale * rng.normal(size=x.shape), x.dtype),
                        tree)


def trees_equal(a, b) -> bool:
    return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


# ------------------------------------------------------------------ plain references
def ref_layer_norm(x, scale, bias, xp=np):
    """``(x - mean) / sqrt(var + eps) * scale + bias`` over the features."""
    mean = xp.mean(x, axis=-1, keepdims=True)
    var = xp.mean((x - mean) ** 2, axis=-1, keepdims=True)
    return (x - mean) / xp.sqrt(var + LN_EPS) * scale + bias


def ref_q(params, obs, act, xp=np):
    """K dense Q-nets with a LayerNorm after the hidden ReLU, member by member: ``(K, B)``."""
    p = params["params"]["Vmap_QNet_0"]
    x = xp.concatenate([obs, act], axis=-1)
    heads = []
    for k in range(K):
        h = xp.maximum(x @ p["Dense_0"]["kernel"][k] + p["Dense_0"]["bias"][k], 0.0)
        h = ref_layer_norm(h, p["LayerNorm_0"]["scale"][k], p["LayerNorm_0"]["bias"][k], xp)
        heads.append((h @ p["Dense_1"]["kernel"][k] + p["Dense_1"]["bias"][k])[:, 0])
    return xp.stack(heads)


def ref_actor(params, obs, xp=np):
    """``tanh(W1 relu(W0 s + b0) + b1)``: no LayerNorm in the actor."""
    p = params["params"]
    h = xp.maximum(obs @ p["Dense_0"]["kernel"] + p["Dense_0"]["bias"], 0.0)
    return xp.tanh(h @ p["Dense_1"]["kernel"] + p["Dense_1"]["bias"])


# ------------------------------------------------------------------ next actions
def test_next_actions_follow_the_episode_rule():
    data = episodes()
    got = next_actions(data)
    chex.assert_shape(got, (96, ACT))
    np.testing.assert_array_equal(got, ref_next_actions(data))
    # inside an episode the next row's action; at an end, a break and the last row its own
    assert np.array_equal(got[0], data["actions"][1].astype(np.float32))
    for j in (12, 19, 30, 95):  # terminal, time-out, successor not stored, last row
        assert np.array_equal(got[j], data["actions"][j].astype(np.float32)), j
    # a time-out ends the episode even where s' is the next row's s; a dict without
    # time-outs has its episodes end at terminals and breaks only
    nxt = data["next_observations"].copy()
    nxt[19] = data["observations"][20]
    joined = {**data, "next_observations": nxt}
    assert np.array_equal(next_actions(joined)[19], data["actions"][19].astype(np.float32))
    no_timeouts = {k: v for k, v in joined.items() if k != "timeouts"}
    np.testing.assert_array_equal(next_actions(no_timeouts)[19],
                                  data["actions"][20].astype(np.float32))


def test_only_an_agent_that_asks_gets_next_actions_on_device():
    data = episodes()
    assert agent_batch_keys(make_agent(config(), OBS, ACT, data)) == BATCH_KEYS + (
        NEXT_ACTIONS,)
    td3 = make_agent(dataclasses.replace(Config(algo="td3_bc"), **TINY), OBS, ACT, data)
    assert agent_batch_keys(td3) == BATCH_KEYS
    assert set(to_device(data)) == set(BATCH_KEYS)
    placed = to_device(data, agent_batch_keys(make_agent(config(), OBS, ACT, data)))
    np.testing.assert_array_equal(placed[NEXT_ACTIONS], ref_next_actions(data))
    # the training loop's runner places what the agent reads
    agent = make_agent(config(), OBS, ACT, data)
    state = seeds.init_seeds(agent, seeds.seed_keys(0, 1))
    _, on_device = seeds.SeedRunner(agent, "vmap").place(state, data)
    np.testing.assert_array_equal(on_device[NEXT_ACTIONS], ref_next_actions(data))


# ------------------------------------------------------------------ the network
def test_layer_norm_critic_matches_a_loop_and_leaves_the_plain_one_unchanged():
    obs = jax.random.normal(jax.random.PRNGKey(1), (B, OBS))
    act = jax.random.uniform(jax.random.PRNGKey(2), (B, ACT), minval=-1, maxval=1)
    plain, normed = EnsembleCritic((16,), K), EnsembleCritic((16,), K, layer_norm=True)
    key = jax.random.PRNGKey(0)
    p_plain = plain.init(key, tile_members(obs, K), tile_members(act, K))
    p_norm = normed.init(key, tile_members(obs, K), tile_members(act, K))
    assert set(p_plain["params"]["Vmap_QNet_0"]) == {"Dense_0", "Dense_1"}
    assert set(p_norm["params"]["Vmap_QNet_0"]) == {"Dense_0", "Dense_1", "LayerNorm_0"}
    # the same dense parameters from the same key: LayerNorm adds, it does not reshuffle
    for name in ("Dense_0", "Dense_1"):
        chex.assert_trees_all_equal(p_plain["params"]["Vmap_QNet_0"][name],
                                    p_norm["params"]["Vmap_QNet_0"][name])
    p_norm = perturbed(p_norm, 4)  # scale and offset away from their 1 / 0 init
    got = normed.apply(p_norm, tile_members(obs, K), tile_members(act, K))
    np.testing.assert_allclose(got, ref_q(host(p_norm), np.asarray(obs), np.asarray(act)),
                               rtol=1e-4, atol=1e-6)


# ------------------------------------------------------------------ one update
def test_actor_loss_matches_a_loop():
    rng = np.random.default_rng(1)
    q, pi, a = rng.normal(size=6), rng.uniform(-1, 1, (6, 3)), rng.uniform(-1, 1, (6, 3))
    loss, lmbda, bc = rebrac_lib.actor_loss(jnp.asarray(q), jnp.asarray(pi), jnp.asarray(a),
                                            BETA_1)
    lam = 1.0 / (sum(abs(x) for x in q) / 6)
    dist = [sum((pi[i, j] - a[i, j]) ** 2 for j in range(3)) for i in range(6)]
    want = sum(BETA_1 * dist[i] - lam * q[i] for i in range(6)) / 6
    np.testing.assert_allclose([loss, lmbda, bc], [want, lam, np.mean(dist)], rtol=1e-5)
    # lambda carries no gradient: d loss / d q = -lambda / B exactly
    dq = jax.grad(lambda q_: rebrac_lib.actor_loss(q_, jnp.asarray(pi), jnp.asarray(a),
                                                   BETA_1)[0])(jnp.asarray(q, jnp.float32))
    np.testing.assert_allclose(dq, np.full(6, -lam / 6), rtol=1e-5)


def test_update_matches_a_plain_derivation():
    data = episodes()
    agent = make_agent(config(actor_lr=1e-2, critic_lr=1e-2, rebrac_actor_bc=BETA_1,
                              rebrac_critic_bc=BETA_2), OBS, ACT, data)
    assert isinstance(agent, ReBRAC) and not agent.config.normalize_states
    placed = to_device(data, agent_batch_keys(agent))
    update, state = jax.jit(agent.update), agent.init(jax.random.PRNGKey(7))
    for i in range(2):  # non-trivial parameters and Adam moments; step 2 runs the actor
        state, _ = update(state, batch_of(placed, 50 + i))
    state = state.replace(target_actor_params=perturbed(state.target_actor_params, 1),
                          target_critic_params=perturbed(state.target_critic_params, 2))
    batch = batch_of(placed, 1)
    new, info = update(state, batch)
    assert float(info["policy_updated"]) == 1.0
    ref = host(batch)
    obs, act, next_obs = ref["observations"], ref["actions"], ref["next_observations"]

    # critic: y = r + gamma (1 - d) (min_k Qbar_k(s', a') - beta_2 ||a' - a_next||^2)
    noise = np.asarray(jax.random.normal(jax.random.split(state.key)[1], (B, ACT)), np.float64)
    smoothed = np.clip(ref_actor(host(state.target_actor_params), next_obs)
                       + np.clip(0.2 * noise, -0.5, 0.5), -1, 1)
    distance = np.array([sum((smoothed[i, j] - ref["next_actions"][i, j]) ** 2
                             for j in range(ACT)) for i in range(B)])
    next_q = ref_q(host(state.target_critic_params), next_obs, smoothed).min(axis=0)
    y = ref["rewards"] + GAMMA * (1 - ref["terminals"]) * (next_q - BETA_2 * distance)
    critic_loss = lambda p, xp: sum(xp.mean((ref_q(p, obs, act, xp)[k] - y) ** 2)
                                    for k in range(K))
    q = ref_q(host(state.critic_params), obs, act)
    np.testing.assert_allclose(
        [info["critic_loss"], info["target_mean"], info["q_mean"], info["rebrac_next_bc"]],
        [critic_loss(host(state.critic_params), np), y.mean(), q.mean(), distance.mean()],
        rtol=1e-5)
    grads = jax.grad(lambda p: critic_loss(p, jnp))(state.critic_params)
    assert_step(new.critic_params, ref_adam(state.critic_params, grads, state.critic_opt_state))

    # actor: beta_1 ||pi(s) - a||^2 - min_k Q_k(s, pi(s)) / mean|.|, on the new critic
    critic = host(new.critic_params)
    pi = ref_actor(host(state.actor_params), obs)
    q_pi = ref_q(critic, obs, pi).min(axis=0)
    lam = 1.0 / np.mean(np.abs(q_pi))  # a constant: no gradient through it

    def actor_loss(p, xp):
        pi_ = ref_actor(p, obs, xp)
        q_ = xp.min(ref_q(critic, obs, pi_, xp), axis=0)
        return xp.mean(BETA_1 * xp.sum((pi_ - act) ** 2, axis=-1) - lam * q_)

    np.testing.assert_allclose(
        [info["actor_loss"], info["rebrac_lambda"], info["rebrac_bc"], info["rebrac_q_pi"]],
        [actor_loss(host(state.actor_params), np), lam,
         np.mean(np.sum((pi - act) ** 2, axis=-1)), q_pi.mean()], rtol=1e-5)
    grads = jax.grad(lambda p: actor_loss(p, jnp))(state.actor_params)
    assert_step(new.actor_params, ref_adam(state.actor_params, grads, state.actor_opt_state))

    # both targets move by Polyak towards the new online nets
    assert_step(new.target_actor_params,
                ref_polyak(new.actor_params, state.target_actor_params))
    assert_step(new.target_critic_params,
                ref_polyak(new.critic_params, state.target_critic_params))


@pytest.mark.parametrize("freq", [2, 3])
def test_actor_and_targets_move_on_the_first_and_every_policy_freq_th_update(freq):
    data = episodes()
    agent = make_agent(config(policy_freq=freq), OBS, ACT, data)
    placed = to_device(data, agent_batch_keys(agent))
    state, update = agent.init(jax.random.PRNGKey(0)), jax.jit(agent.update)
    ran = []
    for i in range(2 * freq):
        new, info = update(state, batch_of(placed, i))
        ran.append(float(info["policy_updated"]))
        moved = not trees_equal(new.actor_params, state.actor_params)
        for part in ("actor_opt_state", "target_actor_params", "target_critic_params"):
            assert trees_equal(getattr(new, part), getattr(state, part)) != moved, (i, part)
        assert not trees_equal(new.critic_params, state.critic_params)  # every update
        assert moved == bool(ran[-1])
        state = new
    assert ran == [float(i % freq == 0) for i in range(2 * freq)]  # as CORL's delayed_updates


def test_actor_metrics_average_over_actor_steps_only():
    data = episodes()
    agent = make_agent(config(), OBS, ACT, data)
    placed = to_device(data, agent_batch_keys(agent))
    _, actor_metrics = jax.eval_shape(agent.actor_step,
                                      jax.eval_shape(agent.init, jax.random.PRNGKey(3)),
                                      batch_of(placed, 0))
    assert set(actor_metrics) <= set(windows.ACTOR_METRICS)
    state, update = agent.init(jax.random.PRNGKey(3)), jax.jit(agent.update)
    per_step = []
    for i in range(4):
        state, info = update(state, batch_of(placed, i))
        per_step.append(info)
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *per_step)
    actor_steps = [m for m in per_step if float(m["policy_updated"]) == 1.0]
    assert len(actor_steps) == 2
    reduced = windows.reduce({k: np.asarray(v)[None] for k, v in stacked.items()}, 4)
    for name in actor_metrics:
        np.testing.assert_allclose(reduced[name][0],
                                   np.mean([float(m[name]) for m in actor_steps]), rtol=1e-5)
    for name in ("critic_loss", "rebrac_next_bc"):
        np.testing.assert_allclose(reduced[name][0],
                                   np.mean([float(m[name]) for m in per_step]), rtol=1e-5)


# ------------------------------------------------------------------ the agents' protocol
def test_seeds_differ_only_through_their_key():
    data = episodes()
    agent = make_agent(config(), OBS, ACT, data)
    assert sweepable("rebrac") == agent.sweepable() == (
        "actor_lr", "critic_lr", "rebrac_actor_bc", "rebrac_critic_bc", "policy_noise",
        "noise_clip")
    keys, values = seeds.seed_keys(0, 2), [0.01, 0.1]
    state = seeds.init_seeds(agent, keys, rebrac_critic_bc=np.asarray(values, np.float32))
    assert np.shape(state.step) == () and state.step.dtype == jnp.int32
    np.testing.assert_allclose(state.hparams.rebrac_critic_bc, values, rtol=1e-6)
    runner = seeds.SeedRunner(agent, "per_seed")
    state, placed = runner.place(state, data)
    first, per_step = runner.chunk(state, placed, 3, 3)
    again, _ = runner.chunk(state, placed, 3, 3)
    chex.assert_trees_all_equal(first, again)  # the same seeds: the same numbers
    leaf = np.asarray(jax.tree.leaves(first.actor_params)[0])
    assert not np.allclose(leaf[0], leaf[1])  # two seeds: two agents
    # a row is what its own key and value give, whatever is beside it
    rows = np.array([1, 1])
    twice = jax.tree.map(lambda x: x[rows], state.replace(step=None)).replace(step=state.step)
    twice, _ = runner.chunk(twice, placed, 3, 3)
    chex.assert_trees_all_equal(seeds.unstack(first, 1), seeds.unstack(twice, 0))
    info = windows.reduce(per_step, 3)
    for metric, value in info.items():
        chex.assert_shape(np.asarray(value), (2,))
        assert np.all(np.isfinite(value)), metric
    diag = seeds.vmapped_diagnostics(agent)(first, batch_of(placed[0], 0), keys)
    for metric, value in diag.items():
        assert np.asarray(value).shape[0] == 2 and np.all(np.isfinite(value)), metric


def test_act_shapes_normalisation_and_key():
    data = episodes()
    agent = make_agent(config(normalize_states=True), OBS, ACT, data)
    params = agent.init(jax.random.PRNGKey(7)).actor_params
    obs = np.random.default_rng(5).normal(3.0, 2.0, (4, OBS))
    o = np.asarray(data["observations"], np.float64)
    want = ref_actor(host(params), (obs - o.mean(0)) / (o.std(0) + 1e-3))
    got = np.asarray(jax.jit(agent.act)(params, jnp.asarray(obs, jnp.float32)))
    chex.assert_shape(got, (4, ACT))
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-6)
    chex.assert_trees_all_equal(agent.act(params, jnp.asarray(obs, jnp.float32),
                                          jax.random.PRNGKey(1)), jnp.asarray(got))
    stacked = jax.tree.map(lambda x: x[None], params)
    batched = seeds.vmapped_act(agent)(stacked, jnp.asarray(obs[None], jnp.float32))
    chex.assert_shape(batched, (1, 4, ACT))


# ------------------------------------------------------------------ config, presets, loop
@pytest.mark.parametrize("field", ["rebrac_actor_bc", "rebrac_critic_bc"])
def test_config_refuses_a_negative_penalty(field):
    with pytest.raises(ValueError, match=field):
        Config(algo="rebrac", **{field: -0.1}).validate()


# CORL's configs/offline/rebrac/<env>/<kind>_v2.yaml: (actor_bc_coef, critic_bc_coef).
CORL_BETAS = {
    "halfcheetah": {"random": (0.001, 0.1), "medium": (0.001, 0.01),
                    "medium-replay": (0.01, 0.001), "medium-expert": (0.01, 0.1),
                    "expert": (0.01, 0.01)},
    "hopper": {"random": (0.001, 0.01), "medium": (0.01, 0.01), "medium-replay": (0.05, 0.5),
               "medium-expert": (0.1, 0.01), "expert": (0.1, 0.1)},
    "walker2d": {"random": (0.01, 0.0), "medium": (0.05, 0.1), "medium-replay": (0.05, 0.01),
                 "medium-expert": (0.01, 0.01), "expert": (0.01, 0.5)},
}


def test_presets_are_corls_configs():
    assert "rebrac" in BASELINES and "rebrac" in PRESETS
    for env, kinds in CORL_BETAS.items():
        for kind, betas in kinds.items():
            p = preset_for("rebrac", kind, env)
            assert (p["rebrac_actor_bc"], p["rebrac_critic_bc"]) == betas, (env, kind)
            assert (p["num_members"], p["hidden_dims"], p["actor_hidden_dims"],
                    p["batch_size"], p["actor_lr"], p["critic_lr"], p["tau"], p["gamma"],
                    p["policy_freq"], p["policy_noise"], p["noise_clip"],
                    p["normalize_states"], p["normalize_rewards"]) == (
                2, (256,) * 3, (256,) * 3, 1024, 1e-3, 1e-3, 5e-3, 0.99, 2, 0.2, 0.5,
                False, False)
            assert "Tarasov" in preset_reason("rebrac", kind, env)
            assert f"{env}-{kind} config" in preset_reason("rebrac", kind, env)
    # no env named: each beta the median of the three envs' values
    p = preset_for("rebrac", "medium-replay")
    assert (p["rebrac_actor_bc"], p["rebrac_critic_bc"]) == (0.05, 0.01)
    assert "median" in preset_reason("rebrac", "medium-replay")


def test_the_training_loop_trains_evaluates_and_checkpoints(hopper_file, tmp_path):
    dataset = open_dataset("hopper-random", path=hopper_file)
    cfg = dataclasses.replace(config(), batch_size=32, hidden_dims=(16, 16),
                              actor_hidden_dims=(16, 16))
    agent = make_agent(cfg, 11, 3, dataset.data)
    opts = LoopOptions(seeds=2, steps=64, eval_every=64, eval_episodes=1,
                       max_episode_steps=20, chunk_steps=32, status_seconds=0.0)
    folder = RunFolder(tmp_path / "run")
    summary = train(agent, dataset, [{}], opts, folder, Collect())
    assert summary["step"] == 64 and all(np.isfinite(summary["runs"][0]["scores"]))
    rec = records.read_jsonl(folder.eval_path)[-1]
    for key in ("critic_loss", "actor_loss", "rebrac_next_bc", "rebrac_lambda", "rebrac_bc"):
        assert np.all(np.isfinite(rec[f"train/{key}"])), key
    assert "train/alpha" not in rec
    # a second call resumes from the checkpoint the first one wrote, and goes on
    longer = dataclasses.replace(opts, steps=96, eval_every=96)
    summary = train(agent, dataset, [{}], longer, RunFolder(tmp_path / "run"), Collect())
    assert summary["step"] == 96
