"""Local Minari datasets, read straight from disk (no `minari` package, no network).

Layout: $MINARI_DATASETS_PATH (default ~/.minari/datasets)/<namespace>/<env>/<name>-vN/data/ with
metadata.json and main_data.hdf5. The HDF5 file has one group `episode_{i}` per episode holding
observations (T + 1 rows: the last is the final next-observation), actions, rewards, terminations and
truncations (T rows each). Minari's mujoco datasets were recorded on gymnasium v5 environments.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import h5py
import numpy as np

from orad.data.dataset import Dataset, from_arrays
from orad.envs import guess_env_from_text
from orad.errors import DatasetError

_ID_PATTERN = re.compile(r"^[A-Za-z0-9_.-]+(/[A-Za-z0-9_.-]+)+-v\d+$")


def datasets_root() -> Path:
    return Path(os.environ.get("MINARI_DATASETS_PATH", Path.home() / ".minari" / "datasets"))


def looks_like_id(text: str) -> bool:
    """'mujoco/hopper/expert-v0' style ids (no '..', so an id cannot leave the datasets folder)."""
    return bool(_ID_PATTERN.match(text)) and ".." not in text.split("/")


def resolve(name_or_path: str | os.PathLike) -> Path:
    """The `data` folder of a Minari dataset given its folder, its data folder, or its id."""
    path = Path(name_or_path)
    candidates = [path, path / "data"]
    if looks_like_id(str(name_or_path)):
        candidates += [datasets_root() / str(name_or_path) / "data"]
    for folder in candidates:
        if (folder / "main_data.hdf5").is_file():
            return folder
    raise DatasetError(f"{name_or_path}: not a Minari dataset (no data/main_data.hdf5 found)")


def is_minari_dir(path: Path) -> bool:
    return (path / "main_data.hdf5").is_file() or (path / "data" / "main_data.hdf5").is_file()


def _env_from_metadata(folder: Path) -> str | None:
    meta_path = folder / "metadata.json"
    if not meta_path.is_file():
        return None
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError) as err:
        raise DatasetError(f"{meta_path}: unreadable metadata.json ({err})") from None
    env_spec = meta.get("env_spec")
    if isinstance(env_spec, str):
        try:
            env_spec = json.loads(env_spec)
        except ValueError:
            env_spec = {"id": env_spec}
    texts = [str(env_spec.get("id", "")) if isinstance(env_spec, dict) else "", str(meta.get("dataset_id", ""))]
    for text in texts:
        spec = guess_env_from_text(text)
        if spec:
            return spec.name
    return None


def _episode_index(name: str) -> int:
    return int(name.split("_", 1)[1])


def read(name_or_path: str | os.PathLike, env: str | None = None) -> Dataset:
    folder = resolve(name_or_path)
    source = str(folder.parent)
    data_file = folder / "main_data.hdf5"
    if not h5py.is_hdf5(data_file):
        raise DatasetError(f"{data_file}: not an HDF5 file (or the file is truncated)")
    parts = {k: [] for k in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")}
    try:
        with h5py.File(data_file, "r") as f:
            names = sorted((k for k in f if re.fullmatch(r"episode_\d+", k)), key=_episode_index)
            if not names:
                raise DatasetError(f"{data_file}: no episode_N groups; the dataset is empty")
            for name in names:
                episode = f[name]
                missing = [k for k in ("observations", "actions", "rewards", "terminations", "truncations") if k not in episode]
                if missing:
                    raise DatasetError(f"{data_file}: {name} is missing {', '.join(missing)}")
                if not isinstance(episode["observations"], h5py.Dataset):
                    raise DatasetError(f"{data_file}: {name}/observations is a dict observation; only arrays are supported")
                obs = episode["observations"][()]
                steps = episode["rewards"].shape[0] if episode["rewards"].ndim else 0
                if obs.ndim != 2 or obs.shape[0] != steps + 1:
                    raise DatasetError(
                        f"{data_file}: {name}/observations has shape {obs.shape}; expected ({steps + 1}, obs_dim)"
                    )
                truncations = episode["truncations"][()].astype(bool)
                terminations = episode["terminations"][()].astype(bool)
                if len(truncations):  # an episode that just stops (no flag) ends by the end of the recording
                    truncations[-1] |= not terminations[-1]
                parts["observations"].append(obs[:-1])
                parts["next_observations"].append(obs[1:])
                parts["actions"].append(episode["actions"][()])
                parts["rewards"].append(episode["rewards"][()])
                parts["terminals"].append(terminations)
                parts["timeouts"].append(truncations)
    except DatasetError:
        raise
    except (OSError, ValueError, TypeError, KeyError) as err:
        raise DatasetError(f"{data_file}: cannot read the Minari dataset ({err})") from None
    try:
        arrays = {k: np.concatenate(v) for k, v in parts.items()}
    except ValueError as err:
        raise DatasetError(f"{data_file}: episodes have inconsistent shapes ({err})") from None
    metadata = {"format": "minari"}
    if (references := reference_scores(folder)) is not None:
        metadata["ref_min_score"], metadata["ref_max_score"] = references
    return from_arrays(arrays, source, env=env or _env_from_metadata(folder), metadata=metadata)


def write(dataset: Dataset, dataset_id: str) -> Path:
    """Export `dataset` in Minari's on-disk layout under $MINARI_DATASETS_PATH/<dataset_id>.

    Each episode's observations get T + 1 rows (the last is its final next observation), as Minari stores them.
    """
    if not looks_like_id(dataset_id):
        raise DatasetError(f"invalid Minari dataset id {dataset_id!r} (expected namespace/name-vN)")
    folder = datasets_root() / dataset_id / "data"
    folder.mkdir(parents=True, exist_ok=True)
    from orad.envs import get_env
    from orad.fileio import atomic_path, write_json

    gym_id = get_env(dataset.env).gym_id if dataset.env else None
    starts, ends = dataset.episode_starts, dataset.episode_ends
    with atomic_path(folder / "main_data.hdf5") as tmp:
        with h5py.File(tmp, "w") as f:
            for i, (start, end) in enumerate(zip(starts, ends)):
                group = f.create_group(f"episode_{i}")
                group["observations"] = np.concatenate(
                    [dataset.observations[start:end + 1], dataset.next_observations[end:end + 1]])
                group["actions"] = dataset.actions[start:end + 1]
                group["rewards"] = dataset.rewards[start:end + 1]
                group["terminations"] = dataset.terminals[start:end + 1]
                group["truncations"] = dataset.timeouts[start:end + 1]
                group.attrs["id"] = i
            f.attrs["total_episodes"] = len(starts)
            f.attrs["total_steps"] = dataset.size
    metadata = {
        "dataset_id": dataset_id, "total_episodes": int(len(starts)), "total_steps": dataset.size,
        "env_spec": json.dumps({"id": gym_id}), "author": "orad", "minari_version": "0.5",
        "eval_env_spec": json.dumps({"id": gym_id, "max_episode_steps": 1000}),
    }
    references = _zoo_references(dataset.env)
    if references is not None:  # Minari's convention: the returns that normalize to 0 and 100
        metadata["ref_min_score"], metadata["ref_max_score"] = references
    write_json(folder / "metadata.json", metadata)
    return folder.parent


def _zoo_references(env: str | None) -> tuple[float, float] | None:
    """The zoo's own v5 random and expert returns for `env` (what orad's datasets are normalized against on
    v5), or None when the zoo has no entry for it."""
    from orad.errors import OradError
    from orad.zoo import env_manifest

    try:
        refs = env_manifest(env)["reference_returns"] if env else None
    except OradError:
        return None
    return (float(refs["random"]), float(refs["expert"])) if refs else None


def reference_scores(folder: Path) -> tuple[float, float] | None:
    """(ref_min_score, ref_max_score) from a Minari dataset's metadata.json, when it has both."""
    try:
        meta = json.loads((folder / "metadata.json").read_text())
    except (OSError, ValueError):
        return None
    low, high = meta.get("ref_min_score"), meta.get("ref_max_score")
    if isinstance(low, (int, float)) and isinstance(high, (int, float)) and high != low:
        return float(low), float(high)
    return None
