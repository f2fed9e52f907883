"""`orad data validate`: load a dataset (which already refuses broken files) and check what loading allows.

Loading refuses what would make training wrong (missing keys, shapes, dtypes, NaN/inf, empty data, sizes
that do not fit the task). Validation adds the protocol checks that are suspicious rather than fatal
(actions outside the action bound, episodes longer than the time limit, flags set on both ends), reported
as warnings.
"""

from __future__ import annotations

import numpy as np

from orad.data.registry import load_dataset


def validate_dataset(name_or_path: str, env: str | None = None, log=lambda _: None) -> dict:
    dataset, spec = load_dataset(name_or_path, env, log=log)
    checks = [
        "all required arrays present, with consistent shapes and numeric dtypes",
        "no NaN or infinite values",
        f"observation size {dataset.obs_dim} and action size {dataset.act_dim} match {spec.gym_id}",
    ]
    warnings = []
    if np.abs(dataset.actions).max() > 1.0 + 1e-6:
        warnings.append(f"actions reach {np.abs(dataset.actions).max():.3g}, outside the action bound [-1, 1]")
    else:
        checks.append("actions inside the action bound [-1, 1]")
    too_long = int((dataset.episode_lengths > spec.max_episode_steps).sum())
    if too_long:
        warnings.append(f"{too_long} episode(s) longer than the {spec.max_episode_steps}-step time limit")
    else:
        checks.append(f"episodes at most {spec.max_episode_steps} steps")
    both = int((dataset.terminals & dataset.timeouts).sum())
    if both:
        warnings.append(f"{both} row(s) flagged both terminal and timeout (treated as terminal)")
    else:
        checks.append("no row is both terminal and timeout")
    return {**dataset.summary(), "env": spec.name, "valid": True, "checks": checks, "warnings": warnings}
