"""The h5py Minari reader against datasets written by the real `minari` package."""

from __future__ import annotations

import json
import subprocess
import sys

import h5py
import numpy as np
import pytest

from mimoq_jax.data import (
    DatasetError,
    DatasetNotFound,
    dataset_returns,
    load_minari,
    minari_data_file,
    minari_dataset_id,
    minari_root,
)

minari = pytest.importorskip("minari")
gym = pytest.importorskip("gymnasium")

DATASET_ID = "mujoco/hopper/test-v0"


@pytest.fixture
def minari_dataset(tmp_path, monkeypatch):
    """A small Hopper-v5 Minari dataset: random actions, short time limit, last episode cut."""
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    env = minari.DataCollector(gym.make("Hopper-v5", max_episode_steps=30), record_infos=False)
    env.action_space.seed(0)
    for ep in range(5):
        env.reset(seed=ep)
        for t in range(30):
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            # The last episode stops early: minari marks it truncated when it flushes.
            if terminated or truncated or (ep == 4 and t == 6):
                break
    env.create_dataset(
        dataset_id=DATASET_ID,
        eval_env="Hopper-v5",
        algorithm_name="random",
        author="test",
        author_email="test@example.invalid",
        code_permalink="https://example.invalid/mimoq-jax",
        description="tiny random Hopper-v5 dataset for reader tests",
    )
    env.close()
    return root


def test_reader_matches_minari(minari_dataset):
    data = load_minari(DATASET_ID, obs_dim=11, act_dim=3)  # root from $MINARI_DATASETS_PATH
    assert minari_root() == minari_dataset
    assert minari_data_file(DATASET_ID).is_file()
    episodes = list(minari.load_dataset(DATASET_ID).iterate_episodes())
    assert len(episodes) == 5
    lengths = [len(ep.actions) for ep in episodes]
    assert data["observations"].shape == (sum(lengths), 11)
    for k in data:
        assert data[k].dtype == np.float32 and data[k].shape[0] == sum(lengths)

    start = 0
    for ep in episodes:
        end = start + len(ep.actions)
        rows = slice(start, end)
        np.testing.assert_array_equal(data["observations"][rows], ep.observations[:-1].astype(np.float32))
        np.testing.assert_array_equal(data["next_observations"][rows], ep.observations[1:].astype(np.float32))
        np.testing.assert_array_equal(data["actions"][rows], ep.actions.astype(np.float32))
        np.testing.assert_array_equal(data["rewards"][rows], ep.rewards.astype(np.float32))
        np.testing.assert_array_equal(data["terminals"][rows], ep.terminations.astype(np.float32))
        np.testing.assert_array_equal(data["timeouts"][rows], ep.truncations.astype(np.float32))
        start = end
    # every episode ends in exactly one of terminal / timeout, so returns line up too
    np.testing.assert_allclose(
        dataset_returns(data), [ep.rewards.sum() for ep in episodes], rtol=1e-5
    )
    assert data["timeouts"][-1] == 1.0  # the early-stopped episode
    # the seeds above give both endings, so both flag mappings are exercised
    assert data["terminals"].sum() >= 1 and data["timeouts"].sum() >= 2


def test_explicit_root_and_dims(minari_dataset, monkeypatch):
    monkeypatch.delenv("MINARI_DATASETS_PATH")
    data = load_minari(DATASET_ID, root=minari_dataset)
    assert data["actions"].shape[1] == 3
    with pytest.raises(DatasetError) as err:
        load_minari(DATASET_ID, root=minari_dataset, obs_dim=17)
    msg = str(err.value)
    assert "\n" not in msg and "main_data.hdf5" in msg and "size 11, expected 17" in msg


def test_missing_dataset_says_where(tmp_path):
    with pytest.raises(DatasetNotFound) as err:
        load_minari("mujoco/hopper/medium-v0", root=tmp_path)
    msg = str(err.value)
    assert "\n" not in msg
    assert str(tmp_path / "mujoco" / "hopper" / "medium-v0" / "data") in msg


def test_malformed_files(tmp_path):
    data_dir = tmp_path / "mujoco" / "hopper" / "bad-v0" / "data"
    data_dir.mkdir(parents=True)
    path = data_dir / "main_data.hdf5"
    with h5py.File(path, "w") as f:
        g = f.create_group("episode_0")
        g["observations"] = np.zeros((5, 11), np.float32)  # should be T+1 = 4 rows
        g["actions"] = np.zeros((3, 3), np.float32)
        g["rewards"] = np.zeros(3)
        g["terminations"] = np.zeros(3, bool)
        g["truncations"] = np.ones(3, bool)
    with pytest.raises(DatasetError) as err:
        load_minari("mujoco/hopper/bad-v0", root=tmp_path)
    msg = str(err.value)
    assert "\n" not in msg and "main_data.hdf5" in msg and "episode_0" in msg and "expected 4" in msg

    with h5py.File(path, "w") as f:
        g = f.create_group("episode_0")
        obs = np.zeros((4, 11), np.float32)
        obs[2, 0] = np.nan
        g["observations"] = obs
        g["actions"] = np.zeros((3, 3), np.float32)
        g["rewards"] = np.zeros(3)
        g["terminations"] = np.zeros(3, bool)
    with pytest.raises(DatasetError) as err:
        load_minari("mujoco/hopper/bad-v0", root=tmp_path)
    assert "missing key 'truncations'" in str(err.value)

    with h5py.File(path, "w"):
        pass
    with pytest.raises(DatasetError) as err:
        load_minari("mujoco/hopper/bad-v0", root=tmp_path)
    assert "empty dataset" in str(err.value)

    path.write_bytes(b"nope")
    with pytest.raises(DatasetError) as err:
        load_minari("mujoco/hopper/bad-v0", root=tmp_path)
    assert "not a readable HDF5 file" in str(err.value)

    (data_dir / "metadata.json").write_text(json.dumps({"data_format": "arrow"}))
    with pytest.raises(DatasetError) as err:
        load_minari("mujoco/hopper/bad-v0", root=tmp_path)
    assert "'arrow' is not supported" in str(err.value)


def test_dataset_id():
    assert minari_dataset_id("hopper-medium") == "mujoco/hopper/medium-v0"
    assert minari_dataset_id("walker2d-medium-replay") == "mujoco/walker2d/medium-replay-v0"


def test_library_does_not_import_minari():
    code = "import sys, mimoq_jax.data; assert 'minari' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
