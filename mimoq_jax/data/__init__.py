"""Offline data: dataset names, D4RL hdf5 (read / write / download), Minari reader.

All loaders return the same transition dict (see `mimoq_jax.data.d4rl`), and every
data problem is a one-line `DatasetError`.
"""

from mimoq_jax.data.d4rl import (
    REQUIRED_KEYS,
    TRANSITION_KEYS,
    DatasetError,
    DatasetNotFound,
    dataset_returns,
    load_d4rl,
    validate_transitions,
    write_d4rl,
)
from mimoq_jax.data.download import download_d4rl, find_d4rl_file, get_d4rl
from mimoq_jax.data.envs import (
    DATASETS,
    ENV_NAMES,
    ENVS,
    REF_SCORES,
    EnvSpec,
    as_spec,
    d4rl_cache_dir,
    d4rl_filename,
    d4rl_url,
    normalized_score,
    parse_env_name,
)
from mimoq_jax.data.minari_reader import load_minari, minari_data_file, minari_dataset_id, minari_root

__all__ = [
    "DATASETS",
    "ENVS",
    "ENV_NAMES",
    "REF_SCORES",
    "REQUIRED_KEYS",
    "TRANSITION_KEYS",
    "DatasetError",
    "DatasetNotFound",
    "EnvSpec",
    "as_spec",
    "d4rl_cache_dir",
    "d4rl_filename",
    "d4rl_url",
    "dataset_returns",
    "download_d4rl",
    "find_d4rl_file",
    "get_d4rl",
    "load_d4rl",
    "load_minari",
    "minari_data_file",
    "minari_dataset_id",
    "minari_root",
    "normalized_score",
    "parse_env_name",
    "validate_transitions",
    "write_d4rl",
]
