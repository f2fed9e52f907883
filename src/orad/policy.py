"""A trained policy that acts on raw environment observations.

It bundles the actors of every seed of a run (stacked on a leading axis) with the observation normalization
of the dataset they were trained on, so callers never normalize by hand:

    policy = orad.load_policy("runs/demo")
    action = policy(obs)                    # raw obs (obs_dim,) or (B, obs_dim), first seed
    actions = policy.act_all_seeds(obs)     # obs (S, B, obs_dim) -> (S, B, act_dim)
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from orad.options import config_from_json
from orad import checkpoint, jaxsetup
from orad.algos import Algorithm, get_algorithm
from orad.envs import EnvSpec, get_env
from orad.errors import RunDirError
from orad.rundir import RunDir


@dataclass(frozen=True, eq=False)
class Policy:
    algo: Algorithm
    algo_config: Any
    env: EnvSpec
    seeds: tuple[int, ...]
    actor_params: Any  # pytree, leading axis = seeds
    critic_params: Any  # pytree, leading axis = seeds
    obs_mean: np.ndarray
    obs_std: np.ndarray
    obs_min: np.ndarray  # range of the training data's observations (raw units)
    obs_max: np.ndarray

    @property
    def obs_bounds_normalized(self) -> tuple[np.ndarray, np.ndarray]:
        """The data's observation range in the normalized space the networks (and the attacks) work in."""
        return self.normalize(self.obs_min), self.normalize(self.obs_max)

    def q_value(self, params, obs_norm, action):
        """Q of one seed's critic (the one attacks target) on normalized observations."""
        return self.algo.q_value(self.algo_config, params, obs_norm, action)

    def deterministic_action(self, params, obs_norm):
        """One seed's differentiable action on normalized observations (what attacks differentiate through)."""
        return self.algo.deterministic_action(self.algo_config, params, obs_norm)

    def act_normalized(self, params, obs_norm, key):
        """One seed's action on normalized observations, as the policy acts (BCQ samples: hence the key)."""
        return self.algo.act(self.algo_config, params, obs_norm, key)

    def attack_model(self, robust_q=None):
        """The networks' functions the attacks see (orad.attacks.AttackModel), on normalized observations."""
        return self.algo.attack_model(self.algo_config, robust_q=robust_q)

    def normalize(self, obs):
        return (obs - self.obs_mean) / self.obs_std

    @functools.cached_property
    def digest(self) -> str:
        """What an evaluation evaluated: a hash of the networks' weights and the observation statistics (the
        same digest is the same policy). A sweep stores it with each evaluation, so that scores of a policy
        trained again, on another machine's build of the data, are never mixed with the first one's."""
        import hashlib

        arrays = [*jax.tree.leaves((self.actor_params, self.critic_params)), self.obs_mean, self.obs_std,
                  self.obs_min, self.obs_max]
        digest = hashlib.sha256(f"{self.algo.name}:{len(self.seeds)}".encode())
        for array in arrays:
            array = np.ascontiguousarray(np.asarray(array))
            digest.update(f"{array.dtype}{array.shape}".encode())
            digest.update(array.tobytes())
        return digest.hexdigest()[:16]

    @functools.cached_property
    def _act_all(self):
        def act_all(params, obs, key):  # params (S, ...), obs (S, B, obs_dim)
            obs = (obs - self.obs_mean) / self.obs_std
            keys = jax.random.split(key, obs.shape[0])
            return jax.vmap(lambda p, o, k: self.algo.act(self.algo_config, p, o, k))(params, obs, keys)

        return jax.jit(act_all)

    def act_all_seeds(self, obs: np.ndarray, key: jax.Array | None = None) -> np.ndarray:
        """Actions of every seed's actor: raw obs (S, B, obs_dim) -> (S, B, act_dim). `key` seeds the
        sampling of stochastic selectors (BCQ); deterministic actors ignore it."""
        key = jax.random.key(0) if key is None else key
        return np.asarray(self._act_all(self.actor_params, jnp.asarray(obs, jnp.float32), key))

    def act(self, obs: np.ndarray, seed_index: int = 0, key: jax.Array | None = None) -> np.ndarray:
        """Action of one seed's actor for raw obs (obs_dim,) or (B, obs_dim)."""
        obs = np.asarray(obs, np.float32)
        batch = obs.reshape(1, -1, self.env.obs_dim)
        tiled = np.broadcast_to(batch, (len(self.seeds), *batch.shape[1:]))
        return self.act_all_seeds(tiled, key)[seed_index].reshape(*obs.shape[:-1], -1)

    __call__ = act


def policy_from_state(algo: Algorithm, algo_config, env: EnvSpec, seeds, state, dataset) -> Policy:
    """The policy of a training state (leading axis = seeds) on `dataset`, as `load_policy` reads it back once
    saved: the actors and critics with the data's observation statistics and range, in float32."""
    obs_mean, obs_std = dataset.observation_stats()
    as32 = lambda x: np.asarray(x, np.float32)  # noqa: E731
    return Policy(algo, algo_config, env, tuple(seeds), algo.actor_params(state), algo.critic_params(state),
                  as32(obs_mean), as32(obs_std), as32(dataset.observations.min(axis=0)),
                  as32(dataset.observations.max(axis=0)))


def load_policy(run_dir: str | os.PathLike) -> Policy:
    """The trained policy of a finished run directory."""
    jaxsetup.configure()
    run = RunDir.at(run_dir)
    if not run.path.is_dir():
        raise RunDirError(f"{run.path}: no such run directory")
    if not run.policy_file.is_file():
        raise RunDirError(f"{run.path}: no trained policy (policy.msgpack missing; has the run finished?)")
    meta = checkpoint.read_meta(run.policy_file)  # its checksum verified: a damaged file is refused here
    try:
        algo = get_algorithm(meta["algo"])
        env = get_env(meta["env"])
        algo_config = config_from_json(algo.config_cls, meta["algo_config"])
        seeds = tuple(int(s) for s in meta["seeds"])
    except (KeyError, TypeError) as err:
        raise RunDirError(f"{run.policy_file}: incomplete policy metadata ({err})") from None
    template_state = jax.vmap(lambda k: algo.init(algo_config, k, env.obs_dim, env.act_dim))(
        jnp.stack([jax.random.key(0)] * len(seeds))
    )
    template = {"actor": algo.actor_params(template_state), "critic": algo.critic_params(template_state)}
    params, _ = checkpoint.load(run.policy_file, template)
    return Policy(
        algo=algo,
        algo_config=algo_config,
        env=env,
        seeds=seeds,
        actor_params=params["actor"],
        critic_params=params["critic"],
        obs_mean=np.asarray(meta["obs_mean"], np.float32),
        obs_std=np.asarray(meta["obs_std"], np.float32),
        obs_min=np.asarray(meta["obs_min"], np.float32),
        obs_max=np.asarray(meta["obs_max"], np.float32),
    )
