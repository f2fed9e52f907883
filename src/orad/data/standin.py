"""A small Hopper-v5 dataset from a simple scripted policy: the embedded default for the demo and the tests.

The policy is linear, a = tanh(W [s; 1]), with W found once by a few minutes of cross-entropy search on
Hopper-v5 (it learns to balance upright for the full 1000 steps, return ~1020, D4RL-normalized ~32).
Episodes add Gaussian action noise whose scale is drawn per episode from [0, NOISE_MAX], so the data mixes
full-length balancing episodes with early falls: enough spread for an offline learner to have something to
learn, in a few seconds of simulation. The build is deterministic given the seed.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from orad.data import d4rl
from orad.data.dataset import Dataset
from orad.envs import ENVS, make_env

NAME = "hopper-standin"
DEFAULT_TRANSITIONS = 50_000
NOISE_MAX = 0.6

# Rows: thigh, leg, foot torques; columns: the 11 Hopper observations, then the bias.
_W = np.array(
    [
        [0.7602, -0.0891, -0.2583, -0.3537, 0.2457, 0.4575, -0.3606, -0.3478, -0.2012, -0.2241, 0.8903, 2.2844],
        [1.1187, 0.1072, 0.622, -0.825, 0.1045, 1.0702, 0.1051, -0.0854, 1.0277, -0.034, 0.1423, -0.4354],
        [-0.0792, 0.2028, -0.1342, -0.4897, -0.6623, -1.3904, 0.6076, -0.6015, 0.3364, 0.2327, -0.4692, 0.1505],
    ]
)


def scripted_action(obs: np.ndarray) -> np.ndarray:
    return np.tanh(_W[:, :-1] @ obs + _W[:, -1])


def build(path: str | os.PathLike, transitions: int = DEFAULT_TRANSITIONS, seed: int = 0) -> Path:
    """Roll the noisy scripted policy in Hopper-v5 for `transitions` steps and write a D4RL-format file."""
    spec = ENVS["hopper"]
    env = make_env(spec)
    rng = np.random.default_rng(seed)
    rows = {k: [] for k in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")}
    qpos, qvel = [], []
    episode = 0
    while len(rows["rewards"]) < transitions:
        obs, _ = env.reset(seed=seed * 100_003 + episode)
        noise = rng.uniform(0.0, NOISE_MAX)
        episode += 1
        while True:
            action = np.clip(scripted_action(obs) + noise * rng.standard_normal(spec.act_dim), -1.0, 1.0)
            data = env.unwrapped.data
            qpos.append(data.qpos.copy())
            qvel.append(data.qvel.copy())
            next_obs, reward, terminated, truncated, _ = env.step(action)
            # The dataset's last row ends its episode too: flag it as a cut (timeout), never as terminal.
            cut = truncated or len(rows["rewards"]) + 1 == transitions
            for key, value in zip(rows, (obs, action, reward, next_obs, terminated, cut and not terminated)):
                rows[key].append(value)
            obs = next_obs
            if terminated or cut:
                break
    env.close()
    dataset = Dataset(
        observations=np.asarray(rows["observations"], np.float32),
        actions=np.asarray(rows["actions"], np.float32),
        rewards=np.asarray(rows["rewards"], np.float32),
        next_observations=np.asarray(rows["next_observations"], np.float32),
        terminals=np.asarray(rows["terminals"], bool),
        timeouts=np.asarray(rows["timeouts"], bool),
        env="hopper",
        source=NAME,
    )
    infos = {"qpos": np.asarray(qpos, np.float32), "qvel": np.asarray(qvel, np.float32)}
    metadata = {"name": NAME, "policy": "scripted linear balancer + per-episode Gaussian noise", "seed": seed}
    return d4rl.write(path, dataset, infos=infos, metadata=metadata)
