"""Reading Minari datasets straight from disk, without the `minari` package.

`minari` pulls in its own dependency tree (and hosting clients) for what is, for Box
observation and action spaces, a plain hdf5 file; reading that file directly keeps
`minari` a test-only dependency. Layout written by minari 0.5 (hdf5 data format):

  <root>/<dataset_id>/data/metadata.json    {"data_format": "hdf5", ...}
  <root>/<dataset_id>/data/main_data.hdf5   groups episode_0, episode_1, ... each with
      observations (T+1, obs)   actions (T, act)   rewards (T,)
      terminations (T,)         truncations (T,)

where `<root>` is `$MINARI_DATASETS_PATH`, else `~/.minari/datasets`, and
`<dataset_id>` looks like `mujoco/hopper/medium-v0`.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import h5py
import numpy as np

from mimoq_jax.data.d4rl import TRANSITION_KEYS, DatasetError, DatasetNotFound, validate_transitions
from mimoq_jax.data.envs import EnvSpec, as_spec

_EPISODE = re.compile(r"episode_(\d+)")
_EPISODE_KEYS = ("observations", "actions", "rewards", "terminations", "truncations")


def minari_root() -> Path:
    """Minari's dataset folder: `$MINARI_DATASETS_PATH`, else `~/.minari/datasets`."""
    env_dir = os.environ.get("MINARI_DATASETS_PATH")
    return Path(env_dir).expanduser() if env_dir else Path("~/.minari/datasets").expanduser()


def minari_dataset_id(spec: EnvSpec | str) -> str:
    """Minari id for a name, e.g. "hopper-medium" -> "mujoco/hopper/medium-v0"."""
    spec = as_spec(spec)
    return f"mujoco/{spec.env}/{spec.dataset}-v0"


def minari_data_file(dataset_id: str, root: str | os.PathLike | None = None) -> Path:
    """`<root>/<dataset_id>/data/main_data.hdf5` (root defaults to `minari_root()`)."""
    base = Path(root).expanduser() if root is not None else minari_root()
    return base / dataset_id / "data" / "main_data.hdf5"


def _check_format(data_dir: Path) -> None:
    meta_path = data_dir / "metadata.json"
    if not meta_path.is_file():
        return  # older or hand-made datasets may lack it; the hdf5 checks still apply
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError) as e:
        raise DatasetError(meta_path, f"unreadable metadata ({e})") from e
    fmt = meta.get("data_format", "hdf5") if isinstance(meta, dict) else "hdf5"
    if fmt != "hdf5":
        raise DatasetError(meta_path, f"data_format {fmt!r} is not supported (only 'hdf5')")


def _read_episode(path: Path, name: str, group: h5py.Group) -> dict[str, np.ndarray]:
    arrays = {}
    for key in _EPISODE_KEYS:
        item = group.get(key)
        if isinstance(item, h5py.Group):
            # Dict / Tuple spaces are stored as nested groups; the agents need flat Box data.
            raise DatasetError(
                path, f"{name}/{key} is a group (Dict/Tuple space); only Box spaces are supported"
            )
        if not isinstance(item, h5py.Dataset):
            raise DatasetError(
                path, f"{name}: missing key '{key}' (expected {', '.join(_EPISODE_KEYS)})"
            )
        arrays[key] = item[()]
    obs, act = arrays["observations"], arrays["actions"]
    if obs.ndim != 2 or act.ndim != 2:
        raise DatasetError(
            path, f"{name}: observations {obs.shape} / actions {act.shape}, expected 2-D arrays"
        )
    steps = act.shape[0]
    if obs.shape[0] != steps + 1:
        raise DatasetError(
            path, f"{name}: observations has {obs.shape[0]} rows, expected {steps + 1} (actions has {steps})"
        )
    for key in ("rewards", "terminations", "truncations"):
        if arrays[key].shape != (steps,):
            raise DatasetError(path, f"{name}: '{key}' has shape {arrays[key].shape}, expected ({steps},)")
    return arrays


def load_minari(
    dataset_id: str,
    root: str | os.PathLike | None = None,
    obs_dim: int | None = None,
    act_dim: int | None = None,
) -> dict[str, np.ndarray]:
    """Loads a Minari (hdf5 format) dataset as the transition dict `load_d4rl` returns.

    Args:
      dataset_id: e.g. "mujoco/hopper/medium-v0".
      root: datasets folder; default `minari_root()`.
      obs_dim, act_dim: expected observation / action sizes (checked when given).

    Returns:
      observations (M, obs), actions (M, act), rewards (M,), next_observations (M, obs),
      terminals (M,), timeouts (M,), float32, M = total steps over episodes in episode
      index order. next_observations = each episode's observations[1:], terminals =
      terminations, timeouts = truncations (so every step is a real transition; unlike
      D4RL nothing needs to be dropped).

    Raises:
      DatasetNotFound: the dataset folder is missing (message says where it looked).
      DatasetError: one line naming the file and the problem.
    """
    path = minari_data_file(dataset_id, root)
    data_dir = path.parent
    if not data_dir.is_dir():
        raise DatasetNotFound(
            dataset_id,
            f"no Minari dataset (looked in {data_dir}; set MINARI_DATASETS_PATH or pass root)",
        )
    _check_format(data_dir)
    if not path.is_file():
        raise DatasetNotFound(path, "no such file (the Minari data folder has no main_data.hdf5)")
    try:
        with h5py.File(path, "r") as f:
            names = sorted(
                (k for k in f.keys() if _EPISODE.fullmatch(k)),
                key=lambda k: int(k.split("_")[1]),  # numeric: episode_10 after episode_9
            )
            if not names:
                raise DatasetError(path, "empty dataset (no episode_<i> groups)")
            episodes = [_read_episode(path, n, f[n]) for n in names]
    except DatasetError:
        raise
    except (OSError, RuntimeError) as e:
        raise DatasetError(path, f"not a readable HDF5 file ({e})") from e

    dims = {(ep["observations"].shape[1], ep["actions"].shape[1]) for ep in episodes}
    if len(dims) > 1:
        raise DatasetError(path, f"episodes disagree on (obs, act) sizes: {sorted(dims)}")
    data = {
        "observations": np.concatenate([ep["observations"][:-1] for ep in episodes]),
        "actions": np.concatenate([ep["actions"] for ep in episodes]),
        "rewards": np.concatenate([ep["rewards"] for ep in episodes]),
        "next_observations": np.concatenate([ep["observations"][1:] for ep in episodes]),
        "terminals": np.concatenate([ep["terminations"] for ep in episodes]),
        "timeouts": np.concatenate([ep["truncations"] for ep in episodes]),
    }
    validate_transitions(data, path, obs_dim, act_dim)
    out = {}
    for k in TRANSITION_KEYS:
        if k in ("terminals", "timeouts"):
            out[k] = (data[k] != 0).astype(np.float32)
        else:
            out[k] = np.ascontiguousarray(data[k], dtype=np.float32)
    return out
