"""Where datasets come from: named datasets built into the cache on first use, or files given by path.

`load_dataset("hopper-standin")` builds the named dataset into $ORAD_HOME/datasets (default
~/.cache/orad/datasets) the first time and reads it afterwards. A path may be a D4RL-format `.hdf5`/`.h5`
file, a `.npz` file or a local Minari dataset folder; a Minari id (`mujoco/hopper/expert-v0`) is looked up
under $MINARI_DATASETS_PATH. The task is taken from the file's metadata, else from its name, else from the
observation/action sizes when they fit one task only; it is always checked against those sizes.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import re
from collections.abc import Callable
from pathlib import Path

from orad.data import builder, d4rl, minari, npz, standin
from orad.data.dataset import Dataset
from orad.envs import ENVS, EnvSpec, get_env, guess_env_from_text
from orad.errors import DatasetError

# name -> function(path, progress) that writes the dataset there.
BUILDERS: dict[str, Callable[[Path, Callable[[int], None]], Path]] = {
    standin.NAME: lambda path, progress: standin.build(path),
    **{name: (lambda path, progress, name=name: builder.build(name, path, progress=progress)) for name in builder.NAMES},
}

_NAME_PATTERN = re.compile(r"^[a-z0-9][a-z0-9_-]*$")


def orad_home() -> Path:
    """Root of orad's cache ($ORAD_HOME, else $XDG_CACHE_HOME/orad, else ~/.cache/orad)."""
    if os.environ.get("ORAD_HOME"):
        return Path(os.environ["ORAD_HOME"]).expanduser()
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")).expanduser() / "orad"


def dataset_names() -> list[str]:
    return list(BUILDERS)


def cached_path(name: str) -> Path:
    if not _NAME_PATTERN.match(name):  # no separators or '..': a name never leaves the cache folder
        raise DatasetError(f"invalid dataset name {name!r}")
    return orad_home() / "datasets" / f"{name}.hdf5"


def expected_size(name: str) -> int | None:
    """Transitions of a named dataset, or None when the zoo cannot build it yet."""
    if name == standin.NAME:
        return standin.DEFAULT_TRANSITIONS
    try:
        return builder.dataset_size(name)
    except DatasetError:
        return None


def build_reason(name: str) -> str | None:
    """Why the named dataset must be built now ("first use", or how the zoo changed), None when the cached file
    is what today's zoo builds."""
    if name not in BUILDERS:
        raise DatasetError(f"unknown dataset {name!r}; valid names: {', '.join(dataset_names())}")
    path = cached_path(name)
    if not path.is_file():
        return "first use"
    return None if name == standin.NAME else builder.stale_reason(name, d4rl.read_metadata(path))


def ensure_built(name: str, log: Callable[[str], None] = lambda _: None, progress: bool = True) -> Path:
    """The cached file of a named dataset, built first if missing or built from another zoo entry (written
    atomically: a killed build leaves no file that could be taken for a finished one)."""
    path = cached_path(name)
    if not build_reason(name):
        return path
    with _build_lock(path, name, log):
        reason = build_reason(name)  # another process may have built it while this one waited
        if reason:
            _build(name, path, reason, log, progress)
    return path


@contextlib.contextmanager
def _build_lock(path: Path, name: str, log: Callable[[str], None]):
    """Hold an exclusive lock beside the cached file while building it, so that sweep workers needing the same
    dataset at once make it once: the second waits, then reads what the first wrote."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise DatasetError(f"cannot create the cache folder {path.parent}: {err.strerror}; set ORAD_HOME") from None
    if not os.access(path.parent, os.W_OK):
        raise DatasetError(f"the cache folder {path.parent} is not writable; set ORAD_HOME to another folder")
    try:
        import fcntl
    except ImportError:  # not POSIX: builds are still atomic, at worst made twice
        yield
        return
    with open(path.parent / f".{path.name}.lock", "a") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            log(f"waiting for another process building dataset {name}")
            fcntl.flock(handle, fcntl.LOCK_EX)
        yield


def _build(name: str, path: Path, reason: str, log: Callable[[str], None], progress: bool) -> None:
    log(f"building dataset {name} into {path} ({reason})")
    with build_progress(name, progress) as bar:
        BUILDERS[name](path, bar)


@contextlib.contextmanager
def build_progress(name: str, enabled: bool = True):
    """A tqdm bar over transitions; yields the callback builders call with the rows they just made."""
    from tqdm import tqdm

    with tqdm(total=expected_size(name), unit="tr", unit_scale=True, desc=f"build {name}",
              disable=None if enabled else True, dynamic_ncols=True) as bar:
        yield bar.update


def _read_path(path: Path, env: str | None) -> Dataset:
    if path.is_dir():
        if minari.is_minari_dir(path):
            return minari.read(path, env)
        raise DatasetError(f"{path}: a folder, but not a Minari dataset (no data/main_data.hdf5)")
    if path.suffix == ".npz":
        return npz.read(path, env)
    return d4rl.read(path, env)


def resolve_env(dataset: Dataset, env: str | None = None) -> EnvSpec:
    """The task of a dataset: explicit > recorded in the file > named in the path > unique by sizes."""
    if env:
        spec = get_env(env)
    elif dataset.env:
        spec = get_env(dataset.env)
    else:
        spec = guess_env_from_text(Path(dataset.source).name) or guess_env_from_text(dataset.source)
        if spec is None:
            fits = [s for s in ENVS.values() if (s.obs_dim, s.act_dim) == (dataset.obs_dim, dataset.act_dim)]
            if len(fits) != 1:
                names = ", ".join(s.name for s in fits) or "none"
                raise DatasetError(
                    f"{dataset.source}: cannot tell which environment this dataset is for (sizes "
                    f"{dataset.obs_dim}/{dataset.act_dim} fit: {names}); pass --env"
                )
            spec = fits[0]
    dataset.check_env(spec)
    return spec


def load_dataset(name_or_path: str | os.PathLike, env: str | None = None, log=lambda _: None,
                 progress: bool = True) -> tuple[Dataset, EnvSpec]:
    """Load a dataset by name or path and resolve (and check) its task. See the module docstring."""
    text = str(name_or_path)
    path = Path(text).expanduser()
    if text in BUILDERS:
        dataset = d4rl.read(ensure_built(text, log, progress), env)
        dataset = dataclasses.replace(dataset, source=text)
    elif path.exists():
        dataset = _read_path(path, env)
    elif minari.looks_like_id(text):
        dataset = minari.read(text, env)
    else:
        raise DatasetError(
            f"{text}: no such file and no dataset of that name; named datasets: {', '.join(dataset_names())} "
            "(or give a path to a .hdf5, .npz or Minari dataset folder)"
        )
    return dataset, resolve_env(dataset, env)
