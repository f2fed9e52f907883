"""Dataset readers and writer on real files: D4RL HDF5, qlearning_dataset semantics, npz, local Minari."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from orad.data import d4rl, minari, npz
from orad.data.dataset import derive_next_observations, from_arrays
from orad.data.registry import load_dataset
from orad.errors import DatasetError


def _two_episode_arrays():
    """Episode A: 3 steps ending by timeout. Episode B: 2 steps ending terminal. Observations are row ids."""
    obs = np.arange(5, dtype=np.float32)[:, None].repeat(11, axis=1)
    return {
        "observations": obs,
        "actions": np.zeros((5, 3), np.float32),
        "rewards": np.arange(5, dtype=np.float32),
        "terminals": np.array([0, 0, 0, 0, 1], bool),
        "timeouts": np.array([0, 0, 1, 0, 0], bool),
    }


def test_derive_next_observations_follows_qlearning_dataset():
    out = derive_next_observations(_two_episode_arrays())
    # Row 2 (the timeout) has no successor in its episode and row 4 is the last row: both dropped.
    np.testing.assert_array_equal(out["observations"][:, 0], [0, 1, 3])
    np.testing.assert_array_equal(out["next_observations"][:, 0], [1, 2, 4])
    # Row 1 now ends episode A by truncation: a timeout, never a terminal, so it bootstraps. Row 3 is cut
    # by the end of the data (D4RL drops the final row even when it is terminal): also a truncation.
    np.testing.assert_array_equal(out["timeouts"], [False, True, True])
    np.testing.assert_array_equal(out["terminals"], [False, False, False])


def test_d4rl_file_without_next_observations(tmp_path):
    path = tmp_path / "hopper_tiny-v2.hdf5"
    with h5py.File(path, "w") as f:
        for key, value in _two_episode_arrays().items():
            f[key] = value
    dataset, spec = load_dataset(path)
    assert spec.name == "hopper"  # guessed from the file name
    assert dataset.size == 3
    np.testing.assert_array_equal(dataset.episode_lengths, [2, 1])


def test_d4rl_round_trip_keeps_every_array_and_flag(small_dataset_path, tmp_path):
    original = d4rl.read(small_dataset_path)
    copy_path = d4rl.write(tmp_path / "copy.hdf5", original, metadata={"note": "copy"})
    copy = d4rl.read(copy_path)
    for key in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts"):
        np.testing.assert_array_equal(getattr(copy, key), getattr(original, key), err_msg=key)
    assert copy.env == "hopper" and copy.metadata["note"] == "copy"
    with h5py.File(small_dataset_path) as f:
        assert f["infos/qpos"].shape == (original.size, 6)
        assert f["infos/qvel"].shape == (original.size, 6)


def test_built_dataset_has_d4rl_episode_semantics(small_dataset_path):
    dataset = d4rl.read(small_dataset_path)
    assert not (dataset.terminals & dataset.timeouts).any()
    assert dataset.episode_lengths.max() <= 1000
    assert dataset.timeouts[-1] or dataset.terminals[-1]  # the last row ends an episode
    # next_observations continue the episode: row i's next obs is row i+1's obs except at episode ends.
    inside = np.setdiff1d(np.arange(dataset.size - 1), dataset.episode_ends)
    np.testing.assert_allclose(dataset.next_observations[inside], dataset.observations[inside + 1])
    # Episodes that hit the time limit are exactly 1000 steps and end with a timeout, not a terminal.
    full = dataset.episode_lengths == 1000
    assert dataset.timeouts[dataset.episode_ends[full]].all()


def test_npz_round_trip(small_dataset_path, tmp_path):
    original = d4rl.read(small_dataset_path)
    path = npz.write(tmp_path / "data.npz", original)
    copy, spec = load_dataset(path)
    assert spec.name == "hopper"
    np.testing.assert_array_equal(copy.observations, original.observations)
    np.testing.assert_array_equal(copy.timeouts, original.timeouts)


def _write_minari(root, dataset, episodes_ids="mujoco/hopper/tiny-v0"):
    """A dataset in Minari's on-disk layout, written with h5py as Minari itself does."""
    folder = root / episodes_ids / "data"
    folder.mkdir(parents=True)
    (folder / "metadata.json").write_text(json.dumps({
        "dataset_id": episodes_ids, "env_spec": json.dumps({"id": "Hopper-v5"}), "total_episodes": 0,
    }))
    with h5py.File(folder / "main_data.hdf5", "w") as f:
        for i, (start, end) in enumerate(zip(dataset.episode_starts, dataset.episode_ends)):
            group = f.create_group(f"episode_{i}")
            obs = np.concatenate([dataset.observations[start:end + 1], dataset.next_observations[end:end + 1]])
            group["observations"] = obs
            group["actions"] = dataset.actions[start:end + 1]
            group["rewards"] = dataset.rewards[start:end + 1]
            group["terminations"] = dataset.terminals[start:end + 1]
            group["truncations"] = dataset.timeouts[start:end + 1]
    return folder.parent


def test_minari_local_dataset_by_path_and_by_id(small_dataset_path, tmp_path, monkeypatch):
    original = d4rl.read(small_dataset_path)
    folder = _write_minari(tmp_path, original)
    by_path, spec = load_dataset(folder)
    assert spec.name == "hopper"
    np.testing.assert_array_equal(by_path.observations, original.observations)
    np.testing.assert_array_equal(by_path.next_observations, original.next_observations)
    np.testing.assert_array_equal(by_path.terminals, original.terminals)
    np.testing.assert_array_equal(by_path.timeouts, original.timeouts)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    by_id, _ = load_dataset("mujoco/hopper/tiny-v0")
    assert by_id.size == original.size


def test_minari_id_cannot_escape_the_datasets_folder():
    assert not minari.looks_like_id("mujoco/../../etc/passwd-v0")
    with pytest.raises(DatasetError):
        load_dataset("mujoco/../../etc/x-v0")


def test_env_guessed_from_unique_sizes_and_refused_when_ambiguous(tmp_path):
    arrays = {
        "observations": np.zeros((4, 17), np.float32), "actions": np.zeros((4, 6), np.float32),
        "rewards": np.zeros(4, np.float32), "next_observations": np.zeros((4, 17), np.float32),
        "terminals": np.zeros(4, bool), "timeouts": np.zeros(4, bool),
    }
    np.savez(tmp_path / "data.npz", **arrays)
    with pytest.raises(DatasetError, match="pass --env"):
        load_dataset(tmp_path / "data.npz")
    _, spec = load_dataset(tmp_path / "data.npz", env="walker2d")
    assert spec.gym_id == "Walker2d-v5"


def test_from_arrays_converts_float64_and_01_flags():
    arrays = {k: np.asarray(v) for k, v in derive_next_observations(_two_episode_arrays()).items()}
    arrays["observations"] = arrays["observations"].astype(np.float64)
    arrays["terminals"] = arrays["terminals"].astype(np.int64)
    dataset = from_arrays(arrays, "mem")
    assert dataset.observations.dtype == np.float32 and dataset.terminals.dtype == np.bool_
