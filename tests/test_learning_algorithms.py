"""Slow learning checks of the comparison algorithms (not in the default suite):

    python -m pytest -m slow tests/test_learning_algorithms.py -s

On Hopper-v5 data of uniformly random actions made here (``MIMOQ_ALGO_DATA`` transitions,
default 100k), each algorithm -- its published settings for hopper-random, shrunk to fit a
2-core CPU: 2 x 64 nets (PBRL and CQL 2 x 32), EDAC with N = 10 instead of 50 and eta = 1,
one seed, ``MIMOQ_ALGO_STEPS`` gradient steps (default 10k; ``ALGO_STEPS`` below for the
exceptions)
-- must end at least 2 normalised points above the normalised return of the data's own
episodes (deterministic policy, 5 episodes). The bar is low because random data is the
hardest D4RL kind for every method (CQL 10.8, EDAC 25.3, PBRL 31.6, TD3+BC 8.5, IQL ~7.9
normalised after 1-3M steps in their papers). TD3-BC and IQL run with their transforms
(state normalisation, reward scaling) read from that data, IQL's actor-lr cosine over the
check's own steps; ReBRAC at its published batch of 1024, its batches carrying the data's
next actions.

What this bar does not say (measured 2026-12-18, one core, this data and evaluation): the
policy that always outputs the zero action scores 5.32, and BC of the data's random
actions (``bc``'s preset, 10k steps) 3.39, which passes the bar. So passing separates a
method from the data's own episodes, not from doing nothing or from imitating the data.

BC cannot beat the data it imitates, so its check is on the demo dataset shipped in the
package (a medium-replay sample of a SAC run: its episodes score 4.1 normalised, the
policy that recorded it 13.9): BC must reach at least the data's own episode score, which
a policy no better than uniformly random actions (about 1) does not.
In process, so the check does not depend on the training program's flags.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from mimoq_jax import windows
from mimoq_jax.algorithms import make_agent
from mimoq_jax.config import LR_DECAY_ALGOS, Config, preset_for
from mimoq_jax.data import dataset_returns, load_d4rl, normalized_score
from mimoq_jax.data.demo import demo_path
from mimoq_jax.data.replay import agent_batch_keys, to_device
from mimoq_jax.evaluation import evaluate
from mimoq_jax.seeds import masked_update_n
from tests.random_data import random_action_dataset

DEFAULT_STEPS = 10_000
# Checks whose budget is not the default 10k updates, and why (MIMOQ_ALGO_STEPS, when set,
# overrides every check's):
ALGO_STEPS: dict[str, int] = {
    # PBRL regresses each of its 10 heads on 20 OOD actions per state besides the data
    # (21 x 256 rows per head per update): 79-82 ms per update on one core here at 2 x 64,
    # so its 10k run at that size (~14 min) would not fit; 5k of them scored 2.92, a miss.
    # At 2 x 32 (``ALGO_HIDDEN``) an update is 31-35 ms and 10k scored 4.05 in 364 s.
    "pbrl": 10_000,
    # CQL's policy learns at its published 3e-5, a tenth of its critic's rate. At 2 x 32
    # (11 ms per update here) one run evaluated every 10k scored 2.11, 1.92, 2.02, 2.27 at
    # 10k-40k, then 6.82 at 50k and 7.12 at 60k; 2 x 64 at 10k scored 2.13-2.18.
    "cql": 50_000,
    # IQL's policy is advantage-weighted regression on the data's actions: at 10k updates
    # it scored 2.17 (2.03 with CORL's state normalisation in place of the authors' reward
    # scaling), at 30k 2.07, below BC of the same data (3.39); at 100k 6.87 (2.3 ms per
    # update, 233 s). Its settings match the authors' code; 100k is 10 % of their 1M, and
    # its actor-lr cosine spans the check's steps either way.
    "iql": 100_000,
    # EDAC runs at eta = 1 here (``shrunk_config``): its diversity term keeps Q low (9 against
    # SAC-N's 193 at 10k), and the actor follows slower: 10k scored 2.13, a miss; 30k 5.44
    # (6.8 ms per update, 203 s on one core).
    "edac": 30_000,
}
# Checks on nets other than the default 2 x 64, and why: the bar is a score, so a check
# may shrink its nets as far as the method still clears it.
ALGO_HIDDEN: dict[str, tuple[int, ...]] = {"pbrl": (32, 32), "cql": (32, 32)}  # their cost
STEPS_OVERRIDE = os.environ.get("MIMOQ_ALGO_STEPS")
DATA_SIZE = int(os.environ.get("MIMOQ_ALGO_DATA", 100_000))
CHUNK = 1000
BAR = 2.0


@pytest.fixture(scope="module")
def hopper_random():
    data = random_action_dataset("Hopper-v5", DATA_SIZE, seed=0)
    score = float(np.mean(normalized_score("hopper", dataset_returns(data))))
    return data, score


def steps_for(algo: str) -> int:
    """The check's number of updates for ``algo``: ``MIMOQ_ALGO_STEPS`` when set, else its
    entry of ``ALGO_STEPS``, else the default."""
    return int(STEPS_OVERRIDE) if STEPS_OVERRIDE else ALGO_STEPS.get(algo, DEFAULT_STEPS)


def shrunk_config(algo: str, kind: str) -> Config:
    """``algo``'s published settings on hopper-``kind``, with 2 x 64 nets (``ALGO_HIDDEN``
    for the exceptions)."""
    hidden = ALGO_HIDDEN.get(algo, (64, 64))
    cfg = dataclasses.replace(Config(algo=algo), **{**preset_for(algo, kind, "hopper"),
                                                    "hidden_dims": hidden,
                                                    "actor_hidden_dims": hidden})
    if algo == "edac":
        # N = 50 in the paper: too slow here. Its hopper-random eta is 0, which makes EDAC
        # SAC-N: the check then repeated SAC-N's run bit for bit (both 4.17, one critic
        # loss), so it runs at eta = 1, An et al.'s setting for most other sets, and
        # exercises the diversity term.
        cfg = dataclasses.replace(cfg, num_members=10, eta=cfg.eta or 1.0)
    if algo in LR_DECAY_ALGOS:
        cfg = dataclasses.replace(cfg, lr_decay_steps=steps_for(algo))  # the program's rule
    return cfg


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["sac_n", "edac", "cql", "pbrl", "td3_bc", "iql", "rebrac"])
def test_algorithm_learns_beyond_random_hopper_data(algo, hopper_random):
    host, data_score = hopper_random
    score, report = train_and_score(shrunk_config(algo, "random"), host)
    report.update(data_score=round(data_score, 2), data_transitions=DATA_SIZE)
    write_report(report)
    assert score >= data_score + BAR, report


@pytest.mark.slow
def test_bc_reaches_the_score_of_the_data_it_imitates():
    host = load_d4rl(demo_path())
    data_score = float(np.mean(normalized_score("hopper", dataset_returns(host))))
    score, report = train_and_score(shrunk_config("bc", "medium-replay"), host)
    report.update(data_score=round(data_score, 2), data="demo")
    write_report(report)
    assert score >= data_score, report


def write_report(report: dict) -> None:
    print(json.dumps(report))
    out = os.environ.get("MIMOQ_ALGO_REPORT")
    if out:
        with Path(out).open("a") as f:
            f.write(json.dumps(report) + "\n")


def train_and_score(cfg: Config, host: dict) -> tuple[float, dict]:
    """``steps_for(cfg.algo)`` updates of one seed on the transition dict ``host``, then the
    deterministic policy's normalised score over 5 Hopper-v5 episodes, and a report."""
    agent = make_agent(cfg, host["observations"].shape[1], host["actions"].shape[1], host)
    data = to_device(host, agent_batch_keys(agent))  # ReBRAC's with the next actions
    state = agent.init(jax.random.PRNGKey(0))
    steps = steps_for(cfg.algo)
    chunk = min(CHUNK, steps)
    run = jax.jit(lambda s: masked_update_n(agent, s, data, chunk, chunk))
    start = time.time()
    for _ in range(steps // chunk):
        state, per_step = run(state)
    jax.block_until_ready(state)
    info = windows.reduce({k: np.asarray(v)[None] for k, v in per_step.items()}, chunk)
    train_s = time.time() - start
    act = jax.jit(agent.act)
    result = evaluate(lambda obs: np.asarray(act(state.actor_params, obs[0]))[None],
                      "Hopper-v5", num_seeds=1, num_episodes=5, seed=1)
    score = float(normalized_score("hopper", np.mean(result.returns)))
    report = {"algo": cfg.algo, "steps": steps, "score": round(score, 2),
              "train_seconds": round(train_s, 1),
              "ms_per_update": round(1e3 * train_s / steps, 2),
              "num_members": cfg.num_members,
              # the last chunk's metrics the agent has (BC: no critic)
              **{f"final_{k}": float(info[k][0]) for k in ("critic_loss", "q_mean", "actor_loss")
                 if k in info}}
    return score, report
