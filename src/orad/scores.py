"""Normalized scores against either reference: D4RL's constants (default, comparable with the paper) or the
v5 references measured on our own zoo (random and expert SAC policies, 100 stochastic episodes each).

    normalized = 100 * (R - R_random) / (R_expert - R_random)
"""

from __future__ import annotations

import numpy as np

from orad.envs import EnvSpec
from orad.errors import ConfigError

REFERENCES = ("d4rl", "v5")


def reference_returns(spec: EnvSpec, reference: str = "d4rl") -> tuple[float, float]:
    if reference == "d4rl":
        return spec.d4rl_random_score, spec.d4rl_expert_score
    if reference == "v5":
        from orad import zoo

        refs = zoo.env_manifest(spec.name)["reference_returns"]
        return float(refs["random"]), float(refs["expert"])
    raise ConfigError(f"unknown score reference {reference!r}; valid: {', '.join(REFERENCES)}")


def normalized_score(spec: EnvSpec, returns, reference: str = "d4rl") -> np.ndarray:
    low, high = reference_returns(spec, reference)
    return 100.0 * (np.asarray(returns, np.float64) - low) / (high - low)
