"""Each algorithm's critic step against a plain re-derivation, from states where the target
critic is NOT the online one, and checks built to fail on the plausible bugs: a target
computed with the online parameters, a diversity term cut off from the gradients, sampled
actions paired with the wrong states or weights, a loose likelihood weight, seeds that
differ only because their initial parameters do.

Every reference below loops over members, rows and samples in Python/NumPy; the library's
own pieces are used only to draw the same random actions (their densities are tested in
test_algorithms).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mimoq_jax.algorithms import make_agent
from mimoq_jax.algorithms.common import repeat_policy_actions
from mimoq_jax.algorithms.cql import sampled_actions
from mimoq_jax.algorithms.pbrl import DECAY_EVERY
from mimoq_jax.config import Config, preset_for
from mimoq_jax.networks import sample_action, tile_members
from tests.random_data import as_batch, random_transitions

OBS, ACT, B, K = 4, 2, 6, 3
SMALL = dict(hidden_dims=(16,), actor_hidden_dims=(16,), batch_size=B, num_members=K,
             normalize_states=False, normalize_rewards=False)  # the updates on raw batches


def small(algo: str, **overrides) -> Config:
    cfg = dataclasses.replace(Config(algo=algo), **preset_for(algo, "medium"))
    return dataclasses.replace(cfg, **{**SMALL, **overrides})


def batch(seed: int = 0) -> dict:
    return as_batch(random_transitions(B, OBS, ACT, seed, action_bound=0.9, terminal_every=4))


def trained_state(agent, steps: int = 4, seed: int = 1):
    """A state after a few updates, its target critic then pushed well away from the online
    one (Polyak alone leaves them within ~1e-3), so a target computed from the online
    parameters gives a clearly different loss."""
    state = agent.init(jax.random.PRNGKey(seed))
    update = jax.jit(agent.update)
    for i in range(steps):
        state, _ = update(state, batch(10 + i))
    noise = jax.tree.map(lambda x, k: 0.3 * jax.random.normal(k, x.shape),
                         state.target_critic_params,
                         _keys_like(state.target_critic_params, seed))
    target = jax.tree.map(jnp.add, state.target_critic_params, noise)
    return state.replace(target_critic_params=target)


def _keys_like(tree, seed: int):
    leaves, treedef = jax.tree.flatten(tree)
    keys = jax.random.split(jax.random.PRNGKey(100 + seed), len(leaves))
    return jax.tree.unflatten(treedef, list(keys))


def q_of(agent, params, obs_row, act_row) -> np.ndarray:
    """Every member's Q at one (s, a) pair: ``(K,)``."""
    k = agent.config.num_members
    return np.asarray(agent.critic.apply(params, jnp.broadcast_to(obs_row, (k, 1, OBS)),
                                         jnp.broadcast_to(act_row, (k, 1, ACT))))[:, 0]


def update_keys(state):
    """The keys ``update`` hands to the critic and actor steps."""
    _, critic_key, actor_key = jax.random.split(state.key, 3)
    return critic_key, actor_key


def min_target(agent, state, b: dict, key, params) -> np.ndarray:
    """``r + gamma (1-d)(min_k Q_k(s', a') [- alpha log pi])`` row by row, with ``params`` as
    the target critic."""
    c = agent.config
    mean, log_std = agent.actor.apply(state.actor_params, b["next_observations"])
    next_act, next_logp = sample_action(key, mean, log_std)
    alpha = float(jnp.exp(state.log_alpha))
    y = np.zeros(B)
    for row in range(B):
        q_min = q_of(agent, params, b["next_observations"][row], next_act[row]).min()
        soft = q_min - alpha * float(next_logp[row]) if c.entropy_bonus else q_min
        y[row] = float(b["rewards"][row]) + c.gamma * (1 - float(b["terminals"][row])) * soft
    return y


def td_loss(agent, state, b: dict, y: np.ndarray) -> float:
    """Sum over members of each member's mean squared error to its row targets ``y``
    (``(B,)`` shared, or ``(K, B)`` per member)."""
    y = np.broadcast_to(y, (agent.config.num_members, B))
    total = 0.0
    for k in range(agent.config.num_members):
        errs = [(q_of(agent, state.critic_params, b["observations"][r], b["actions"][r])[k]
                 - y[k, r]) ** 2 for r in range(B)]
        total += float(np.mean(errs))
    return total


# ------------------------------------------------------------------ min-head algorithms
@pytest.mark.parametrize("algo", ["mimoq", "sac_n", "edac"])
def test_min_target_critic_loss_uses_the_target_critic(algo):
    agent = make_agent(small(algo, entropy_bonus=True), OBS, ACT)
    state, b = trained_state(agent), batch(1)
    critic_key, _ = update_keys(state)
    _, info = jax.jit(agent.update)(state, b)
    y = min_target(agent, state, b, critic_key, state.target_critic_params)
    want = td_loss(agent, state, b, y)
    got = float(info["td_loss"] if algo == "edac" else info["critic_loss"])
    np.testing.assert_allclose(got, want, rtol=1e-4)
    # The same derivation with the online critic as target is far off: a bug that used
    # the online parameters would fail the check above.
    wrong = td_loss(agent, state, b, min_target(agent, state, b, critic_key,
                                                state.critic_params))
    assert abs(wrong - want) > 1e-2 * abs(want)


def test_a_zero_target_std_backs_up_the_policys_mode():
    """``target_action_std=0``: a' = tanh(mean) and log pi(a'|s') the policy's density at
    its mode, derived here in NumPy without the library's sampler."""
    agent = make_agent(small("mimoq", entropy_bonus=True, target_action_std=0.0), OBS, ACT)
    state, b = trained_state(agent), batch(1)
    _, info = jax.jit(agent.update)(state, b)
    mean, log_std = (np.asarray(x, np.float64) for x in agent.actor.apply(
        state.actor_params, b["next_observations"]))
    mode = np.tanh(mean)
    logp = np.sum(-log_std - 0.5 * np.log(2 * np.pi) - np.log(1 - mode ** 2), axis=-1)
    alpha, c = float(jnp.exp(state.log_alpha)), agent.config
    y = np.array([float(b["rewards"][r]) + c.gamma * (1 - float(b["terminals"][r])) * (
        q_of(agent, state.target_critic_params, b["next_observations"][r], mode[r]).min()
        - alpha * logp[r]) for r in range(B)])
    np.testing.assert_allclose(float(info["critic_loss"]), td_loss(agent, state, b, y),
                               rtol=1e-4)
    # The paper's draw (std 1) gives another loss from the same state and key.
    paper = make_agent(small("mimoq", entropy_bonus=True), OBS, ACT)
    assert abs(float(jax.jit(paper.update)(state, b)[1]["critic_loss"])
               - float(info["critic_loss"])) > 1e-3 * abs(float(info["critic_loss"]))
    with pytest.raises(ValueError, match="target_action_std must lie in"):
        small("mimoq", target_action_std=1.5).validate()


def test_edac_diversity_term_reaches_the_critic_gradient():
    """eta only enters through the similarity term: if that term were cut off from the
    gradient (a stop_gradient), eta = 0 and eta = 5 would give the same critic update."""
    agent = make_agent(small("edac"), OBS, ACT)
    base, b = trained_state(agent), batch(2)
    update = jax.jit(agent.update)
    outs = {}
    for eta in (0.0, 5.0):
        own = base.hparams.own.replace(eta=jnp.float32(eta))
        state = base.replace(hparams=base.hparams.replace(own=own))
        outs[eta] = update(state, b)
    (s0, i0), (s5, i5) = outs[0.0], outs[5.0]
    np.testing.assert_allclose(float(i0["td_loss"]), float(i5["td_loss"]), rtol=1e-6)
    leaves0, leaves5 = jax.tree.leaves(s0.critic_params), jax.tree.leaves(s5.critic_params)
    assert max(float(jnp.max(jnp.abs(x - y))) for x, y in zip(leaves0, leaves5)) > 1e-6
    # ... and in the direction that lowers the similarity.
    sim = lambda params: _similarity(agent, params, b)
    assert sim(s5.critic_params) < sim(s0.critic_params)


def _similarity(agent, params, b) -> float:
    from mimoq_jax.algorithms.edac import gradient_similarity
    obs, act = tile_members(b["observations"], K), tile_members(b["actions"], K)
    q, pull = jax.vjp(lambda a: agent.critic.apply(params, obs, a), act)
    return float(gradient_similarity(pull(jnp.ones_like(q))[0]))


# ------------------------------------------------------------------ CQL
def test_cql_pairs_each_state_with_its_own_sampled_actions():
    agent = make_agent(small("cql", num_members=2, cql_num_actions=3, cql_lagrange=False),
                       OBS, ACT)
    state, b = trained_state(agent), batch(3)
    critic_key, _ = update_keys(state)
    target_key, sample_key = jax.random.split(critic_key)
    _, info = jax.jit(agent.update)(state, b)
    actions, log_density = map(np.asarray, sampled_actions(agent, state, b, sample_key))
    m = actions.shape[0]
    hp = state.hparams.own
    temp, weight = float(hp.cql_temperature), float(hp.cql_alpha)
    penalty = np.zeros(2)
    for k in range(2):
        lse = []
        for row in range(B):  # row's state with row's own m sampled actions
            z = [(q_of(agent, state.critic_params, b["observations"][row], actions[i, row])[k]
                  - log_density[i, row]) / temp for i in range(m)]
            lse.append(temp * np.log(np.sum(np.exp(z))))
        q_data = [q_of(agent, state.critic_params, b["observations"][r], b["actions"][r])[k]
                  for r in range(B)]
        penalty[k] = np.mean(lse) - np.mean(q_data)
    y = min_target(agent, state, b, target_key, state.target_critic_params)
    td = td_loss(agent, state, b, y)
    np.testing.assert_allclose(float(info["td_loss"]), td, rtol=1e-4)
    np.testing.assert_allclose(float(info["cql_penalty"]), penalty.mean(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(float(info["critic_loss"]), td + weight * penalty.sum(),
                               rtol=1e-4)
    # Pairing row b's samples with another row's state changes the term.
    shuffled = actions[:, ::-1]
    q_wrong = [q_of(agent, state.critic_params, b["observations"][0], shuffled[i, 0])[0]
               for i in range(m)]
    q_right = [q_of(agent, state.critic_params, b["observations"][0], actions[i, 0])[0]
               for i in range(m)]
    assert not np.allclose(q_wrong, q_right)


# ------------------------------------------------------------------ PBRL
@pytest.mark.parametrize("step", [0, 70_000])
def test_pbrl_critic_loss_pairs_states_actions_and_weights(step):
    agent = make_agent(small("pbrl", pbrl_num_ood_actions=2, pbrl_ood_warmup_steps=50_000),
                       OBS, ACT)
    state, b = trained_state(agent), batch(4)
    state = state.replace(step=jnp.asarray(step, jnp.int32))
    critic_key, _ = update_keys(state)
    next_key, ood_key, ood_next_key = jax.random.split(critic_key, 3)
    _, info = jax.jit(agent.update)(state, b)
    c, hp, n = agent.config, state.hparams.own, agent.config.pbrl_num_ood_actions

    # beta_ood by hand: linear 5 -> 1 over the warm-up, then / 1.01 per 1000 steps, floor.
    if step < c.pbrl_ood_warmup_steps:
        w_s = hp.pbrl_ood_start + (hp.pbrl_ood_mid - hp.pbrl_ood_start) * step / c.pbrl_ood_warmup_steps
    else:
        epochs = (step - c.pbrl_ood_warmup_steps) // DECAY_EVERY
        w_s = max(hp.pbrl_ood_mid / c.pbrl_ood_decay ** epochs, hp.pbrl_ood_min)
    np.testing.assert_allclose(float(info["pbrl_beta_ood"]), float(w_s), rtol=1e-5)

    # In distribution: member k's own target head, minus beta_in x the heads' std.
    mean, log_std = agent.actor.apply(state.actor_params, b["next_observations"])
    next_act, _ = sample_action(next_key, mean, log_std)
    y = np.zeros((K, B))
    for row in range(B):
        heads = q_of(agent, state.target_critic_params, b["next_observations"][row],
                     next_act[row])
        for k in range(K):
            y[k, row] = float(b["rewards"][row]) + c.gamma * (1 - float(b["terminals"][row])) * (
                heads[k] - float(hp.pbrl_beta_in) * np.std(heads, ddof=1))
    loss_in = td_loss(agent, state, b, y)

    # OOD: n policy actions at s (weight beta_ood) and n at s' (weight 0.1), each scored
    # at its own state by the online critic; pseudo-target max(Q_k - w std_j Q_j, 0).
    act_s, _ = repeat_policy_actions(agent, state.actor_params, b["observations"], n, ood_key)
    act_n, _ = repeat_policy_actions(agent, state.actor_params, b["next_observations"], n,
                                     ood_next_key)
    sq = np.zeros(K)
    pairs = [(b["observations"][r], act_s[i, r], float(w_s)) for i in range(n) for r in range(B)]
    pairs += [(b["next_observations"][r], act_n[i, r], c.pbrl_ood_next_weight)
              for i in range(n) for r in range(B)]
    for obs_row, act_row, w in pairs:
        heads = q_of(agent, state.critic_params, obs_row, act_row)
        target = np.maximum(heads - w * np.std(heads, ddof=1), 0.0)
        sq += (heads - target) ** 2
    loss_ood = float(np.sum(sq / len(pairs)))
    np.testing.assert_allclose(float(info["pbrl_loss_in"]), loss_in, rtol=1e-4)
    np.testing.assert_allclose(float(info["pbrl_loss_ood"]), loss_ood, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(float(info["critic_loss"]), loss_in + loss_ood, rtol=1e-4)


# ------------------------------------------------------------------ MIMO-Q's actor
def test_beta_q_scaled_weight_is_beta_times_mean_abs_min_q_exactly():
    """The actor step runs after this update's critic step: recompute the weight from the
    critic it sees and the actions it samples, to float rounding."""
    agent = make_agent(small("mimoq", beta_q_scaled=True), OBS, ACT)
    state, b = trained_state(agent), batch(5)
    state = state.replace(hparams=state.hparams.replace(beta=jnp.float32(0.7)),
                          step=jnp.zeros((), jnp.int32))  # an actor step is due
    critic_key, actor_key = update_keys(state)
    after_critic, _ = agent.algorithm.critic_step(agent, state, b, critic_key)
    _, info = jax.jit(agent.update)(state, b)
    mean, log_std = agent.actor.apply(state.actor_params, b["observations"])
    act_pi, _ = sample_action(actor_key, mean, log_std)
    q_min = [q_of(agent, after_critic.critic_params, b["observations"][r], act_pi[r]).min()
             for r in range(B)]
    np.testing.assert_allclose(float(info["beta_effective"]), 0.7 * np.mean(np.abs(q_min)),
                               rtol=1e-5)
    # The pre-critic-step critic gives a measurably different weight (the order matters).
    q_before = [q_of(agent, state.critic_params, b["observations"][r], act_pi[r]).min()
                for r in range(B)]
    assert abs(np.mean(np.abs(q_before)) - np.mean(np.abs(q_min))) > 1e-6
