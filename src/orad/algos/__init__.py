"""The registry of offline RL algorithms.

An algorithm is a module of pure functions over its own state pytree and an `ALGORITHM` entry
(`common.Algorithm`) naming them, so the training loop, checkpoints, defenses, attacks and evaluation treat
every algorithm alike. Adding one is a new module and its entry in the tuple below (docs/EXTENDING.md).

Each `update` is one round of the paper's Algorithm 1: policy evaluation (critic steps, J(Q)) and policy
improvement (actor step, J(pi)) on fresh mini-batches, with the `Defense` (defenses.py) added to the
objective it regularizes. The training loop (training.py) scans it and vmaps it over seeds.
"""

from __future__ import annotations

from orad.algos import bcq, cql, iql, td3bc
from orad.algos.common import Algorithm
from orad.errors import ConfigError

ALGORITHMS: dict[str, Algorithm] = {a.name: a for a in (td3bc.ALGORITHM, cql.ALGORITHM, bcq.ALGORITHM,
                                                          iql.ALGORITHM)}


def get_algorithm(name: str) -> Algorithm:
    key = name.strip().lower().replace("+", "").replace("-", "").replace("_", "")
    if key not in ALGORITHMS:
        raise ConfigError(f"unknown algorithm {name!r}; valid algorithms: {', '.join(sorted(ALGORITHMS))}")
    return ALGORITHMS[key]
