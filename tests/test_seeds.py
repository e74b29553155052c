"""Tests for mimoq_jax.seeds: vmapped seeds and hparam sweeps, and the sharded seed axis.

Reuses the agent and jitted single-seed functions of ``test_agent.py`` (same shapes: the
compiled executables are shared, which keeps this file cheap).
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import subprocess
import sys

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mimoq_jax import seeds
from mimoq_jax.algorithms import make_agent
from mimoq_jax.seeds import init_seeds, seed_keys, state_axes, vmapped_act, vmapped_chunk
from tests.test_agent import ACT, AGENT, CHUNK, DEFAULT_LR, INIT, N_STEPS, OBS, make_data

S = 3
SHARDED_SCRIPT = pathlib.Path(__file__).with_name("sharded_seeds_check.py")


@pytest.fixture(scope="module")
def sharded_run():
    """Start the 2-device check in a subprocess right away; it runs while the other tests
    here do, and ``test_sharded_equals_unsharded`` collects it."""
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               # Compile time dominates this check; the backend's -O level does not change
               # what is compared (both runs use the same flags).
               XLA_FLAGS="--xla_force_host_platform_device_count=2 "
                         "--xla_backend_optimization_level=0")
    # As a module from the repo root: the check imports this checkout, installed or not.
    proc = subprocess.Popen([sys.executable, "-m", "tests.sharded_seeds_check"], env=env,
                            cwd=SHARDED_SCRIPT.parent.parent, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    yield proc
    if proc.poll() is None:
        proc.kill()
        proc.wait()


@pytest.fixture(scope="module")
def keys():
    # Seeds 0 and 2 share a key and differ in beta only; seeds 0 and 1 differ in key only.
    k = seed_keys(0, 2)
    return jnp.stack([k[0], k[1], k[0]])


BETAS = np.array([0.0, 0.0, 1.0], np.float32)


@pytest.fixture(scope="module")
def seeded(sharded_run, keys):
    """Initial seeded state (kept on the host), and the result of a vmapped chunk of
    ``N_STEPS`` updates on one shared dataset (every step's metrics, ``(S, N_STEPS)``)."""
    state = init_seeds(AGENT, keys, beta=BETAS)
    host = jax.tree.map(np.asarray, state)
    data = make_data(seed=20)
    out, info = vmapped_chunk(AGENT, N_STEPS)(jax.tree.map(jnp.asarray, host), data,
                                              np.int32(N_STEPS))
    return host, data, out, info


def _seed(tree, i: int):
    """Seed i of a seeded state (the shared step stays as it is)."""
    return jax.tree.map(lambda x: jnp.asarray(x[i]), tree.replace(step=None)).replace(
        step=jnp.asarray(tree.step))


def test_seeded_state_axes(seeded):
    host, _, out, info = seeded
    for state in (host, out):
        assert np.shape(state.step) == ()  # shared, not vmapped
        for leaf in jax.tree.leaves(state.replace(step=None)):
            assert leaf.shape[0] == S
        np.testing.assert_array_equal(np.asarray(state.hparams.beta), BETAS)
    assert int(out.step) == N_STEPS
    for value in info.values():
        chex.assert_shape(value, (S, N_STEPS))
    chex.assert_tree_all_finite(info)
    axes = state_axes(host)
    assert axes.step is None and set(jax.tree.leaves(axes)) == {0}


def test_init_seeds_matches_single_seed_init(seeded, keys):
    host, _, _, _ = seeded
    for i in range(S):
        # Same key, same lr: equal to the single-seed init up to beta (set per seed).
        single = INIT(keys[i], DEFAULT_LR)
        single = single.replace(hparams=single.hparams.replace(beta=jnp.float32(BETAS[i])))
        chex.assert_trees_all_close(_seed(host, i), single, rtol=1e-6, atol=0)


def test_vmapped_chunk_equals_separate_runs(seeded):
    host, data, out, info = seeded
    for i in range(S):
        single_state, single_info = CHUNK(_seed(host, i), data)
        chex.assert_trees_all_close(_seed(out, i), single_state, rtol=1e-5, atol=1e-6)
        chex.assert_trees_all_close(jax.tree.map(lambda x: x[i], info), single_info,
                                    rtol=1e-5, atol=1e-6)


def _differ(a, b) -> bool:
    return any(not np.allclose(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_seeds_differ(seeded):
    host, _, out, _ = seeded
    for state in (host, out):
        assert _differ(_seed(state, 0).actor_params, _seed(state, 1).actor_params)
        assert _differ(_seed(state, 0).critic_params, _seed(state, 1).critic_params)
    assert _differ(_seed(out, 0).key, _seed(out, 1).key)


def test_beta_sweep_changes_actor(seeded):
    host, _, out, _ = seeded
    # Seeds 0 and 2: same key, so identical at init ...
    chex.assert_trees_all_equal(_seed(host, 0).actor_params, _seed(host, 2).actor_params)
    chex.assert_trees_all_equal(_seed(host, 0).critic_params, _seed(host, 2).critic_params)
    # ... and beta = 0 vs 1 is the only thing that makes them differ after updates.
    assert _differ(_seed(out, 0).actor_params, _seed(out, 2).actor_params)


def test_vmapped_act(seeded):
    _, _, out, _ = seeded
    obs = jnp.asarray(np.random.default_rng(8).normal(size=(S, 5, OBS)), jnp.float32)
    acts = vmapped_act(AGENT)(out.actor_params, obs)
    chex.assert_shape(acts, (S, 5, ACT))
    assert float(jnp.max(jnp.abs(acts))) <= 1.0
    for i in range(S):
        np.testing.assert_allclose(np.asarray(acts[i]),
                                   np.asarray(AGENT.act(_seed(out, i).actor_params, obs[i])),
                                   rtol=1e-5, atol=1e-6)


def test_an_equal_agent_gets_the_same_jitted_functions():
    """Agents are hashable by value: a second agent of the same config (a second run in
    the process) is handed the jitted functions, and so the executables, of the first."""
    twin = make_agent(dataclasses.replace(AGENT.config), AGENT.obs_dim, AGENT.act_dim)
    assert twin is not AGENT and twin == AGENT
    for make in (lambda a: seeds.one_seed_chunk(a, N_STEPS),
                 lambda a: seeds.vmapped_chunk(a, N_STEPS), seeds.vmapped_act,
                 seeds.vmapped_diagnostics):
        assert make(twin) is make(AGENT)
    other = make_agent(dataclasses.replace(AGENT.config, batch_size=AGENT.config.batch_size
                                           + 1), AGENT.obs_dim, AGENT.act_dim)
    assert seeds.one_seed_chunk(other, N_STEPS) is not seeds.one_seed_chunk(AGENT, N_STEPS)
    assert seeds.one_seed_chunk(AGENT, N_STEPS + 1) is not seeds.one_seed_chunk(AGENT,
                                                                                N_STEPS)


def test_sharded_equals_unsharded(sharded_run):
    try:
        output, _ = sharded_run.communicate(timeout=240)
    except subprocess.TimeoutExpired:
        sharded_run.kill()
        output, _ = sharded_run.communicate()
        pytest.fail(f"sharded check timed out:\n{output}")
    assert sharded_run.returncode == 0, output
    assert output.strip().splitlines()[-1] == "OK", output


def test_first_of_many_seeds_is_the_one_seed_run():
    """README, "Sweeps in one process": ``--seeds=n --seed=s`` repeats the run ``--seed=s``
    in its first seed only; its second is not the run ``--seed=s+1``."""
    many = np.asarray(seed_keys(1, 3))
    np.testing.assert_array_equal(many[0], np.asarray(seed_keys(1, 1))[0])
    assert not np.array_equal(many[1], np.asarray(seed_keys(2, 1))[0])
    assert len({tuple(k) for k in many}) == 3
