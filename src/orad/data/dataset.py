"""The one in-memory dataset type, and the checks every loaded file goes through.

Conventions (those of D4RL's `qlearning_dataset`, made explicit):
- row i is the transition (observations[i], actions[i], rewards[i], next_observations[i]);
- terminals[i] is True when the environment ended the episode at that transition (the target must not
  bootstrap); timeouts[i] is True when the episode was cut by the time limit (or by the end of the data) after
  row i: next_observations[i] is still a real observation and the target *does* bootstrap from it;
- an episode ends at every row with terminals or timeouts set, and at the last row.
"""

from __future__ import annotations

import os

from dataclasses import dataclass, field

import numpy as np

from orad.envs import EnvSpec
from orad.errors import DatasetError

# std floor of TD3+BC's state normalization (sfujim/TD3_BC: std + 1e-3, ddof 0).
OBS_STD_EPS = 1e-3

FLOAT_KEYS = ("observations", "actions", "rewards", "next_observations")
FLAG_KEYS = ("terminals", "timeouts")


@dataclass(frozen=True, eq=False)
class Dataset:
    """Offline transitions. Arrays have a leading axis N; see the module docstring for the flag semantics."""

    observations: np.ndarray  # (N, obs_dim) float32
    actions: np.ndarray  # (N, act_dim) float32
    rewards: np.ndarray  # (N,) float32
    next_observations: np.ndarray  # (N, obs_dim) float32
    terminals: np.ndarray  # (N,) bool
    timeouts: np.ndarray  # (N,) bool
    env: str | None = None  # short task name ("hopper") when known
    source: str = "<memory>"  # file or dataset name, for messages
    metadata: dict = field(default_factory=dict)

    @property
    def size(self) -> int:
        return int(self.rewards.shape[0])

    @property
    def obs_dim(self) -> int:
        return int(self.observations.shape[1])

    @property
    def act_dim(self) -> int:
        return int(self.actions.shape[1])

    @property
    def episode_ends(self) -> np.ndarray:
        """Indices of the last row of each episode."""
        ends = self.terminals | self.timeouts
        ends = ends.copy()
        ends[-1] = True
        return np.flatnonzero(ends)

    @property
    def episode_starts(self) -> np.ndarray:
        return np.concatenate([[0], self.episode_ends[:-1] + 1])

    @property
    def episode_lengths(self) -> np.ndarray:
        return self.episode_ends - self.episode_starts + 1

    @property
    def episode_returns(self) -> np.ndarray:
        cumulative = np.concatenate([[0.0], np.cumsum(self.rewards, dtype=np.float64)])
        return cumulative[self.episode_ends + 1] - cumulative[self.episode_starts]

    def observation_stats(self) -> tuple[np.ndarray, np.ndarray]:
        """(mean, std) used to normalize observations; std has TD3+BC's floor added."""
        mean = self.observations.mean(axis=0, dtype=np.float64)
        std = self.observations.std(axis=0, dtype=np.float64) + OBS_STD_EPS
        return mean.astype(np.float32), std.astype(np.float32)

    def summary(self) -> dict:
        returns = self.episode_returns
        return {
            "source": self.source,
            "env": self.env,
            "transitions": self.size,
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "episodes": int(len(returns)),
            "terminals": int(self.terminals.sum()),
            "timeouts": int(self.timeouts.sum()),
            "return_mean": float(returns.mean()),
            "return_std": float(returns.std()),
            "return_min": float(returns.min()),
            "return_max": float(returns.max()),
            "episode_length_mean": float(self.episode_lengths.mean()),
            "action_min": float(self.actions.min()),
            "action_max": float(self.actions.max()),
        }

    def check_env(self, spec: EnvSpec) -> None:
        """Refuse a dataset whose observation or action size is not the task's."""
        if (self.obs_dim, self.act_dim) != (spec.obs_dim, spec.act_dim):
            raise DatasetError(
                f"{self.source}: observations of size {self.obs_dim} and actions of size {self.act_dim} do not match "
                f"{spec.gym_id} (observations {spec.obs_dim}, actions {spec.act_dim})"
            )


def memory_bytes() -> int:
    """This machine's physical memory (a generous 64 GiB where it cannot be read)."""
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, ValueError, OSError):
        return 64 << 30


def check_claimed_arrays(source: str, claims: dict[str, tuple[tuple[int, ...], np.dtype]],
                         numeric: set[str] | None = None) -> None:
    """Refuse, before anything is read, arrays whose header claims a non-numeric dtype or more bytes than half
    this machine's memory: a damaged or hostile header is a clear error, never an allocation failure or a
    machine swapping itself to death. `numeric`: the names that must hold numbers (default: all)."""
    total = 0
    for name, (shape, dtype) in claims.items():
        dtype = np.dtype(dtype)
        if (numeric is None or name in numeric) and dtype.kind not in "biuf":
            raise DatasetError(f"{source}: '{name}' has dtype {dtype}; expected numbers or booleans")
        total += int(np.prod(shape, dtype=np.float64) * dtype.itemsize)
    if total > memory_bytes() // 2:
        raise DatasetError(f"{source}: its arrays claim {total / 2**30:.1f} GiB, more than half of this machine's "
                           f"{memory_bytes() / 2**30:.0f} GiB of memory; refusing to read it (damaged header?)")


def _where(source: str) -> str:
    """The prefix naming a file in an error message ("" inside helpers whose callers add it)."""
    return f"{source}: " if source else ""


def _as_float32(name: str, array: np.ndarray, source: str) -> np.ndarray:
    if not (np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)):
        raise DatasetError(f"{_where(source)}'{name}' has dtype {array.dtype}; expected a floating-point array")
    array = np.asarray(array, dtype=np.float32)
    bad = ~np.isfinite(array)
    if bad.any():
        row = int(np.argwhere(bad)[0][0])
        raise DatasetError(f"{_where(source)}'{name}' holds {int(bad.sum())} NaN or infinite values (first at row {row})")
    return array


def _as_flags(name: str, array: np.ndarray, source: str) -> np.ndarray:
    if array.dtype == np.bool_:
        return array
    if not (np.issubdtype(array.dtype, np.integer) or np.issubdtype(array.dtype, np.floating)):
        raise DatasetError(f"{_where(source)}'{name}' has dtype {array.dtype}; expected booleans (or 0/1)")
    if not np.isin(array, (0, 1)).all():
        raise DatasetError(f"{_where(source)}'{name}' must hold only 0/1 (or True/False) values")
    return array.astype(bool)


def from_arrays(
    arrays: dict[str, np.ndarray], source: str, env: str | None = None, metadata: dict | None = None
) -> Dataset:
    """Validate raw arrays (D4RL key names, `next_observations` required) and build a `Dataset`.

    Every problem is reported as a `DatasetError` that names the source and the key.
    """
    missing = [k for k in (*FLOAT_KEYS, *FLAG_KEYS) if k not in arrays]
    if missing:
        raise DatasetError(f"{source}: missing key(s) {', '.join(missing)}")
    out = {k: _as_float32(k, np.asarray(arrays[k]), source) for k in FLOAT_KEYS}
    out.update({k: _as_flags(k, np.asarray(arrays[k]), source) for k in FLAG_KEYS})

    if out["rewards"].ndim == 0:
        raise DatasetError(f"{source}: 'rewards' is a scalar; expected one value per transition")
    n = out["rewards"].shape[0]
    if n == 0:
        raise DatasetError(f"{source}: the dataset is empty (0 transitions)")
    expected_ndim = {"observations": 2, "actions": 2, "next_observations": 2, "rewards": 1, "terminals": 1, "timeouts": 1}
    for key, ndim in expected_ndim.items():
        array = out[key]
        if key in ("rewards", "terminals", "timeouts") and array.ndim == 2 and array.shape[1] == 1:
            array = out[key] = array[:, 0]  # (N, 1) columns are common; accept them
        if array.ndim != ndim:
            raise DatasetError(f"{source}: '{key}' has shape {array.shape}; expected {ndim} dimension(s)")
        if array.shape[0] != n:
            raise DatasetError(f"{source}: '{key}' has {array.shape[0]} rows but 'rewards' has {n}")
    if out["observations"].shape[1] == 0 or out["actions"].shape[1] == 0:
        raise DatasetError(f"{source}: observations and actions must have at least one dimension")
    if out["next_observations"].shape[1] != out["observations"].shape[1]:
        raise DatasetError(
            f"{source}: 'next_observations' has {out['next_observations'].shape[1]} columns but "
            f"'observations' has {out['observations'].shape[1]}"
        )
    return Dataset(**out, env=env, source=source, metadata=dict(metadata or {}))


def derive_next_observations(arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """D4RL `qlearning_dataset`: next_observations[i] = observations[i + 1].

    Rows that end by timeout have no valid successor in the file (the next row starts a new episode), so they
    are dropped, as is the last row; the row before a dropped timeout becomes the episode's last row and is
    flagged as a timeout (truncation), keeping episode boundaries without ever marking it terminal.
    """
    # every value is checked before rows are dropped: a NaN in a dropped row still means a damaged file
    arrays = {**arrays, **{k: _as_float32(k, np.asarray(arrays[k]), "") for k in ("observations", "actions", "rewards")}}
    obs = arrays["observations"]
    terminals = _as_flags("terminals", np.asarray(arrays["terminals"]), "").reshape(-1)
    timeouts = _as_flags("timeouts", np.asarray(arrays["timeouts"]), "").reshape(-1)
    n = len(terminals)
    if n < 2:
        raise DatasetError("too few rows to derive next_observations (need at least 2)")
    keep = np.zeros(n, dtype=bool)
    keep[:-1] = ~timeouts[:-1]
    out = {k: np.asarray(arrays[k])[keep] for k in ("observations", "actions", "rewards", "terminals")}
    out["next_observations"] = obs[1:][keep[:-1]]
    # The row just before each dropped timeout (or before the end of the data) ends its episode by truncation.
    ends_by_cut = np.zeros(n, dtype=bool)
    dropped = np.flatnonzero(~keep)
    before = dropped - 1
    before = before[(before >= 0) & keep[np.clip(before, 0, n - 1)]]
    ends_by_cut[before] = True
    out["timeouts"] = (ends_by_cut & ~terminals)[keep]
    return out
