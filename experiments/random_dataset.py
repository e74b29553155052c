"""A D4RL-layout dataset of uniformly random actions in a Gymnasium MuJoCo env.

Used by the learning check and by ``experiments.collect`` as a cheap data source. Episodes
end on termination or after ``max_episode_steps`` (stored as a D4RL time-out).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np


def random_action_dataset(gym_id: str, size: int, seed: int = 0,
                          max_episode_steps: int = 1000) -> dict[str, np.ndarray]:
    """``size`` transitions with actions ~ U(action box); D4RL keys, float32 / bool."""
    env = gym.make(gym_id)
    rng = np.random.default_rng(seed)
    low, high = env.action_space.low, env.action_space.high
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    out = {"observations": np.empty((size, obs_dim), np.float32),
           "actions": rng.uniform(low, high, (size, act_dim)).astype(np.float32),
           "rewards": np.empty(size, np.float32),
           "next_observations": np.empty((size, obs_dim), np.float32),
           "terminals": np.zeros(size, bool), "timeouts": np.zeros(size, bool)}
    obs, _ = env.reset(seed=seed)
    t = 0
    for i in range(size):
        nxt, reward, terminated, truncated, _ = env.step(out["actions"][i])
        t += 1
        out["observations"][i], out["next_observations"][i] = obs, nxt
        out["rewards"][i] = reward
        out["terminals"][i] = terminated
        out["timeouts"][i] = (truncated or t >= max_episode_steps) and not terminated
        if terminated or out["timeouts"][i]:
            obs, _ = env.reset()
            t = 0
        else:
            obs = nxt
    out["timeouts"][-1] |= not out["terminals"][-1]  # the last episode is cut by the file end
    env.close()
    return out
