"""Batched stochastic rollouts of a SAC behaviour policy: datasets, snapshot scores and reference returns.

`n_envs` environments step in lockstep with one jitted policy call per step. Everything random is derived
from the seed (environment reset seeds per slot and episode, action noise per step via `fold_in`), so the same
call gives the same arrays, bit for bit, on one machine. Each slot produces a contiguous stream of episodes;
the streams are concatenated slot by slot; a stream's unfinished last episode ends with a timeout (a cut),
never a terminal, as in D4RL.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from orad.algos import sac
from orad.envs import EnvSpec, make_env

KEYS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts", "qpos", "qvel",
        "action_log_probs")


ActFn = Callable[[np.ndarray, int], tuple[np.ndarray, np.ndarray]]  # (obs (B, o), t) -> (actions, log_probs)


@functools.lru_cache(maxsize=None)  # one compiled policy per config: many snapshots are rolled out per run
def _policy_fn(config: sac.SACConfig):
    @jax.jit
    def policy(params, obs, key):
        params = jax.tree.map(lambda p: p.astype(jnp.float32), params)
        return sac.sample_action(config, params, obs, key)

    return policy


def sac_behaviour(config: sac.SACConfig, params, seed: int) -> ActFn:
    """Stochastic actions of a SAC actor; the noise of step t is `fold_in(key(seed), t)`."""
    policy, base_key = _policy_fn(config), jax.random.key(seed)

    def act(obs: np.ndarray, t: int):
        actions, log_probs = policy(params, jnp.asarray(obs), jax.random.fold_in(base_key, t))
        return np.asarray(actions), np.asarray(log_probs)

    return act


def uniform_behaviour(act_dim: int, seed: int) -> ActFn:
    """Uniform random actions in [-1, 1] (SAC's warm-up steps); log-density -|A| log 2."""
    def act(obs: np.ndarray, t: int):
        rng = np.random.default_rng([seed, t])
        return rng.uniform(-1, 1, (len(obs), act_dim)).astype(np.float32), np.full(len(obs), -act_dim * np.log(2.0))

    return act


def _reset_seed(seed: int, slot: int, episode: int) -> int:
    return (seed * 1_000 + slot) * 100_000 + episode


def collect(
    act: ActFn,
    spec: EnvSpec,
    transitions: int,
    seed: int,
    n_envs: int = 32,
    on_progress: Callable[[int], None] = lambda _: None,
) -> dict[str, np.ndarray]:
    """`transitions` rows of D4RL-format data (plus qpos, qvel, action_log_probs) from the behaviour `act`."""
    n_envs = max(1, min(n_envs, transitions))
    per_slot = -(-transitions // n_envs)
    envs = [make_env(spec) for _ in range(n_envs)]
    episode_index = np.zeros(n_envs, np.int64)
    obs = np.stack([env.reset(seed=_reset_seed(seed, j, 0))[0] for j, env in enumerate(envs)]).astype(np.float32)
    # Rows go straight into (slot, step) arrays allocated at the first step: a list of per-step arrays stacked
    # at the end held the data twice (plus per-array overhead) at the peak of a 2M-transition build.
    streams: dict[str, np.ndarray] = {}

    def put(key: str, t: int, value) -> None:
        value = np.asarray(value)
        if key not in streams:
            streams[key] = np.empty((n_envs, per_slot, *value.shape[1:]), value.dtype)
        streams[key][:, t] = value

    for t in range(per_slot):
        actions, log_probs = act(obs, t)
        row = {k: np.zeros((n_envs, *shape), dtype) for k, shape, dtype in (
            ("next_observations", (spec.obs_dim,), np.float32), ("rewards", (), np.float32),
            ("terminals", (), bool), ("timeouts", (), bool), ("qpos", (envs[0].unwrapped.data.qpos.size,), np.float32),
            ("qvel", (envs[0].unwrapped.data.qvel.size,), np.float32))}
        new_obs = np.empty_like(obs)
        for j, env in enumerate(envs):
            data = env.unwrapped.data
            row["qpos"][j], row["qvel"][j] = data.qpos, data.qvel
            next_obs, reward, terminated, truncated, _ = env.step(actions[j])
            row["next_observations"][j], row["rewards"][j] = next_obs, reward
            row["terminals"][j] = terminated
            row["timeouts"][j] = (truncated or t == per_slot - 1) and not terminated
            if terminated or truncated:
                episode_index[j] += 1
                next_obs, _ = env.reset(seed=_reset_seed(seed, j, int(episode_index[j])))
            new_obs[j] = next_obs
        for key, value in (("observations", obs), ("actions", actions), ("action_log_probs", log_probs), *row.items()):
            put(key, t, value)
        obs = new_obs
        on_progress(n_envs)
    for env in envs:
        env.close()
    # (n_envs, per_slot, ...) -> slot-major streams -> cut to the requested size.
    out = {k: streams[k].reshape(n_envs * per_slot, *streams[k].shape[2:])[:transitions] for k in KEYS}
    if not out["terminals"][-1]:
        out["timeouts"][-1] = True
    return out


def rollout_returns(config: sac.SACConfig, params, spec: EnvSpec, episodes: int, seed: int) -> np.ndarray:
    """Returns of `episodes` full episodes of the stochastic policy, all run in parallel."""
    envs = [make_env(spec) for _ in range(episodes)]
    obs = np.stack([env.reset(seed=_reset_seed(seed, j, 0))[0] for j, env in enumerate(envs)]).astype(np.float32)
    returns = np.zeros(episodes)
    alive = np.ones(episodes, bool)
    act = sac_behaviour(config, params, seed)
    t = 0
    while alive.any():
        actions = act(obs, t)[0]
        for j in np.flatnonzero(alive):
            next_obs, reward, terminated, truncated, _ = envs[j].step(actions[j])
            obs[j] = next_obs
            returns[j] += reward
            alive[j] = not (terminated or truncated)
        t += 1
    for env in envs:
        env.close()
    return returns
