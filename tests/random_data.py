"""A D4RL-layout dataset of uniformly random actions in a Gymnasium MuJoCo env.

Used by the learning check and the tests as a cheap data source. Episodes end on
termination or after ``max_episode_steps`` (stored as a D4RL time-out).
"""

from __future__ import annotations

import numpy as np

from mimoq_jax.data.eval_env import EvalEnv
from mimoq_jax.data.replay import ROW_KEYS
from mimoq_jax.stepper import BatchedEnvs


def random_action_dataset(env: EvalEnv | str, size: int, seed: int = 0,
                          max_episode_steps: int = 1000) -> dict[str, np.ndarray]:
    """``size`` transitions with actions ~ U(action box), one env; D4RL keys, float32 / bool.

    The first episode is reset with ``seed``, later ones continue the env's own stream;
    the file's last episode ends in a time-out unless it terminated.
    """
    envs = BatchedEnvs(env, 1, max_episode_steps)
    rng = np.random.default_rng(seed)
    actions = rng.uniform(envs.act_low, envs.act_high, (size, envs.act_dim)).astype(np.float32)
    out = {k: [] for k in ROW_KEYS}
    envs.reset([seed])
    for i in range(size):
        rows, _, _ = envs.step(actions[i:i + 1])
        for k in ROW_KEYS:
            out[k].append(rows[k][0])
    envs.close()
    data = {k: np.stack(v) for k, v in out.items()}
    data["timeouts"][-1] |= not data["terminals"][-1]  # the last episode is cut by the file end
    return data
