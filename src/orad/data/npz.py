"""`.npz` files with D4RL's array names (loaded with allow_pickle=False: no code can run from a file)."""

from __future__ import annotations

import os
import zipfile
from pathlib import Path

import numpy as np

from orad.data.dataset import Dataset, check_claimed_arrays, derive_next_observations, from_arrays
from orad.errors import DatasetError
from orad.fileio import atomic_path


def read(path: str | os.PathLike, env: str | None = None) -> Dataset:
    path = Path(path)
    source = str(path)
    if not path.is_file():
        raise DatasetError(f"{source}: no such file")
    try:
        claims = _claims(path)
        check_claimed_arrays(source, claims, numeric=set(claims) - {"env"})
        with np.load(path, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as err:
        raise DatasetError(f"{source}: not a readable .npz file ({err})") from None
    stored_env = arrays.pop("env", None)
    if stored_env is not None and stored_env.ndim == 0 and stored_env.dtype.kind == "U":
        env = env or str(stored_env)
    if "next_observations" not in arrays and all(
        k in arrays for k in ("observations", "actions", "rewards", "terminals", "timeouts")
    ):
        try:
            arrays = derive_next_observations(arrays)
        except (DatasetError, IndexError, ValueError) as err:
            raise DatasetError(f"{source}: {err}") from None
    return from_arrays(arrays, source, env=env)


def _claims(path: Path) -> dict:
    """{name: (shape, dtype)} from each member's .npy header, read without reading (or allocating) the data."""
    claims = {}
    with zipfile.ZipFile(path) as archive:
        for member in archive.namelist():
            with archive.open(member) as stream:
                version = np.lib.format.read_magic(stream)
                read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                               else np.lib.format.read_array_header_2_0)
                shape, _, dtype = read_header(stream)
            claims[member.removesuffix(".npy")] = (shape, dtype)
    return claims


def write(path: str | os.PathLike, dataset: Dataset) -> Path:
    path = Path(path)
    arrays = {
        "observations": dataset.observations,
        "actions": dataset.actions,
        "rewards": dataset.rewards,
        "next_observations": dataset.next_observations,
        "terminals": dataset.terminals,
        "timeouts": dataset.timeouts,
    }
    if dataset.env:
        arrays["env"] = np.array(dataset.env)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
    return path
