"""The algorithms' numbers are pinned: a few updates of TD3+BC, CQL and BCQ, undefended and with each defense,
from one seed on fixed synthetic data, must give the parameters and metrics recorded in
`tests/data/algo_reference.json` (written before the shared-skeleton refactor of issue 17 by
`python tests/test_algo_reference.py --record`). A refactor that changes any number fails here."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from orad import defenses, replay
from orad.algos import get_algorithm

REFERENCE = Path(__file__).parent / "data" / "algo_reference.json"
RECORDED_ALGORITHMS = ("td3bc", "cql", "bcq")
CASES = [(algo, defense) for algo in RECORDED_ALGORITHMS for defense in ("none", "critic", "actor")]
UPDATES = 6
SMALL = {"hidden": (32, 32), "batch_size": 64}


OBS_DIM, ACT_DIM = 11, 3


def _data() -> replay.Transition:
    rng = np.random.default_rng(0)
    n, obs_dim, act_dim = 1000, OBS_DIM, ACT_DIM
    obs = rng.normal(size=(n, obs_dim)).astype(np.float32)
    return replay.Transition(obs=jnp.asarray(obs), action=jnp.asarray(rng.uniform(-1, 1, (n, act_dim)), jnp.float32),
                             reward=jnp.asarray(rng.normal(size=n), jnp.float32),
                             next_obs=jnp.asarray(obs + 0.1 * rng.normal(size=obs.shape), jnp.float32),
                             done=jnp.asarray(rng.uniform(size=n) < 0.05, jnp.float32))


def updated(algo_name: str, defense_kind: str):
    """UPDATES updates from one seed on the fixed data: (algo, config, state before, state after, last metrics)."""
    algo = get_algorithm(algo_name)
    extra = {"vae_hidden": (32, 32)} if algo_name == "bcq" else {}
    config = algo.config_cls(**SMALL, **extra)
    data = _data()
    before = algo.init(config, jax.random.key(7), OBS_DIM, ACT_DIM)
    defense = defenses.make_defense(defenses.DefenseConfig(kind=defense_kind, lam=0.5), algo, config,
                                    data.obs.min(axis=0), data.obs.max(axis=0))
    step = jax.jit(lambda s: algo.update(config, s, data, defense))
    state = before
    for _ in range(UPDATES):
        state, metrics = step(state)
    return algo, config, before, state, metrics


def fingerprint(algo, state) -> dict:
    """Sums, absolute sums and the first values of the actor's and the critics' parameters (metrics are not
    pinned: their definitions may be unified)."""
    groups = {"actor": algo.actor_params(state), "critic": algo.critic_params(state)}
    out = {}
    for name, params in groups.items():
        flat = np.concatenate([np.asarray(x, np.float64).ravel() for x in jax.tree.leaves(params)])
        out[name] = {"sum": float(flat.sum()), "abs_sum": float(np.abs(flat).sum()), "first": flat[:8].tolist()}
    return out


@pytest.mark.parametrize("algo_name,defense_kind", CASES)
def test_the_algorithms_numbers_are_the_recorded_ones(algo_name, defense_kind):
    """The recorded numbers, and on the same updates the contract every algorithm's update meets
    (test_algorithms.assert_update_contract)."""
    from test_algorithms import assert_update_contract

    recorded = json.loads(REFERENCE.read_text())[f"{algo_name}/{defense_kind}"]
    algo, config, before, after, metrics = updated(algo_name, defense_kind)
    now = fingerprint(algo, after)
    for group in ("actor", "critic"):
        for key in ("sum", "abs_sum", "first"):
            np.testing.assert_allclose(now[group][key], recorded[group][key], rtol=1e-6, atol=1e-6,
                                       err_msg=f"{algo_name}/{defense_kind} {group} {key}")
    assert_update_contract(algo, config, defense_kind, before, after, metrics, UPDATES, OBS_DIM, ACT_DIM)


if __name__ == "__main__" and "--record" in sys.argv:
    cases = {f"{a}/{d}": updated(a, d) for a, d in CASES}
    REFERENCE.write_text(json.dumps({k: fingerprint(c[0], c[3]) for k, c in cases.items()}, indent=1) + "\n")
    print(f"wrote {REFERENCE}")
