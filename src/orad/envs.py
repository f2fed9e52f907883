"""The MuJoCo tasks orad knows, their gymnasium v5 ids, sizes and D4RL reference scores.

D4RL normalizes a return R as 100 * (R - R_random) / (R_expert - R_random) with per-task constants
(REF_MIN_SCORE / REF_MAX_SCORE of D4RL's gym locomotion tasks). Those constants were measured on gym v2 /
mujoco-py; on v5 they are only approximate, which is why v5 references of our own are added later.
"""

from __future__ import annotations

from dataclasses import dataclass
from orad.errors import ConfigError

@dataclass(frozen=True)
class EnvSpec:
    name: str  # short name used in dataset names: "hopper"
    gym_id: str  # gymnasium id: "Hopper-v5"
    obs_dim: int
    act_dim: int
    max_episode_steps: int
    d4rl_random_score: float
    d4rl_expert_score: float


ENVS: dict[str, EnvSpec] = {
    spec.name: spec
    for spec in (
        EnvSpec("hopper", "Hopper-v5", 11, 3, 1000, -20.272305, 3234.3),
        EnvSpec("halfcheetah", "HalfCheetah-v5", 17, 6, 1000, -280.178953, 12135.0),
        EnvSpec("walker2d", "Walker2d-v5", 17, 6, 1000, 1.629008, 4592.3),
    )
}

# Accepted spellings, so that "Hopper-v5", "hopper-v2" (D4RL) and "hopper" all name the same task.
_ALIASES = {
    **{spec.name: spec.name for spec in ENVS.values()},
    **{spec.gym_id.lower(): spec.name for spec in ENVS.values()},
    "walker": "walker2d",
    "half_cheetah": "halfcheetah",
    "cheetah": "halfcheetah",
}


def get_env(name: str) -> EnvSpec:
    """Look up a task by short name or gymnasium id (case-insensitive, any -vN suffix)."""
    key = name.strip().lower()
    if key not in _ALIASES:
        key = key.rsplit("-v", 1)[0] if "-v" in key else key
    if key not in _ALIASES:
        valid = ", ".join(sorted(ENVS))
        raise ConfigError(f"unknown environment {name!r}; valid environments: {valid}")
    return ENVS[_ALIASES[key]]


def guess_env_from_text(text: str) -> EnvSpec | None:
    """The task whose name appears in a file name or id such as 'hopper_medium-v2.hdf5', or None."""
    lowered = text.lower().replace("_", "").replace("-", "")
    # halfcheetah before cheetah-free names; walker2d before walker.
    for name in ("halfcheetah", "walker2d", "hopper"):
        if name in lowered:
            return ENVS[name]
    return None


_warnings_filtered = False


def _filter_mujoco_warnings() -> None:
    """HalfCheetah-v5's XML uses an attribute MuJoCo 4 deprecates; MuJoCo prints that once per environment
    built (32 times per dataset build). Known deprecation notes are dropped; every other warning is shown."""
    global _warnings_filtered
    if _warnings_filtered:
        return
    _warnings_filtered = True
    import sys

    import mujoco

    def handler(message: str) -> None:
        if "settotalmass" not in message:
            print(f"MuJoCo warning: {message}", file=sys.stderr)

    mujoco.set_mju_user_warning(handler)


def make_env(spec: EnvSpec, **kwargs):
    """A gymnasium v5 environment for the task (imported lazily: gymnasium + mujoco are slow to import)."""
    import gymnasium as gym

    _filter_mujoco_warnings()
    return gym.make(spec.gym_id, **kwargs)
