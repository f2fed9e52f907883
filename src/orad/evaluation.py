"""Batched, seeded evaluation in gymnasium v5 environments.

All episodes of all seeds step together: one environment per (seed, episode), one jitted actor call per time
step for the whole (S, E) batch. Episode e of every seed starts from `env_seed + e` (the authors evaluate
with seeds 12345 + i), so seeds are compared on the same start states and a rerun gives the same returns.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from orad.envs import make_env
from orad.errors import ConfigError
from orad.policy import Policy
from orad.scores import normalized_score, reference_returns

DEFAULT_ENV_SEED = 12345


@dataclass(frozen=True)
class EvalResult:
    env: str
    seeds: tuple[int, ...]
    returns: np.ndarray  # (S, E) raw episode returns
    lengths: np.ndarray  # (S, E) episode lengths
    normalized: np.ndarray  # (S, E) normalized scores against `reference`
    reference: str = "d4rl"

    def summary(self) -> dict:
        return {
            "env": self.env,
            "seeds": list(self.seeds),
            "episodes_per_seed": int(self.returns.shape[1]),
            "return_mean": float(self.returns.mean()),
            "return_std": float(self.returns.std()),
            "normalized_mean": float(self.normalized.mean()),
            "normalized_std": float(self.normalized.std()),
            "reference": self.reference,
            "per_seed": [
                {"seed": s, "return_mean": float(r.mean()), "normalized_mean": float(n.mean()),
                 "length_mean": float(l.mean())}
                for s, r, n, l in zip(self.seeds, self.returns, self.normalized, self.lengths)
            ],
            "returns": self.returns.tolist(),
            "normalized": self.normalized.tolist(),
            "lengths": self.lengths.tolist(),
        }


def evaluate(policy: Policy, episodes: int = 10, env_seed: int = DEFAULT_ENV_SEED, max_steps: int | None = None,
             reference: str = "d4rl") -> EvalResult:
    """Run `episodes` episodes per seed of `policy`; raw returns and scores normalized against `reference`
    ("d4rl": D4RL's constants, comparable with the paper; "v5": the zoo's own v5 random/expert returns)."""
    if not isinstance(episodes, int) or episodes <= 0:
        raise ConfigError(f"--episodes must be a positive integer (got {episodes!r})")
    if not isinstance(env_seed, int) or env_seed < 0:
        raise ConfigError(f"--env-seed must be a non-negative integer (got {env_seed!r})")
    spec = policy.env
    reference_returns(spec, reference)  # fail early on an unknown reference or a missing zoo entry
    n_seeds = len(policy.seeds)
    horizon = max_steps or spec.max_episode_steps
    envs = [[make_env(spec) for _ in range(episodes)] for _ in range(n_seeds)]
    obs = np.zeros((n_seeds, episodes, spec.obs_dim), np.float32)
    for s in range(n_seeds):
        for e in range(episodes):
            obs[s, e], _ = envs[s][e].reset(seed=env_seed + e)
    returns = np.zeros((n_seeds, episodes))
    lengths = np.zeros((n_seeds, episodes), np.int64)
    alive = np.ones((n_seeds, episodes), bool)
    for _ in range(horizon):
        actions = policy.act_all_seeds(obs)  # finished episodes keep their last obs: fixed shapes, one compile
        for s, e in zip(*np.nonzero(alive)):
            next_obs, reward, terminated, truncated, _ = envs[s][e].step(actions[s, e])
            obs[s, e] = next_obs
            returns[s, e] += reward
            lengths[s, e] += 1
            if terminated or truncated:
                alive[s, e] = False
        if not alive.any():
            break
    for row in envs:
        for env in row:
            env.close()
    return EvalResult(spec.name, policy.seeds, returns, lengths, normalized_score(spec, returns, reference), reference)
