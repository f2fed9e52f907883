"""Batched, seeded evaluation in gymnasium v5 environments, clean or under an observation attack.

All episodes of all seeds step together: one environment per (seed, episode), one jitted call per time step
for the whole (S, E) batch (attack included: each seed's attack uses that seed's own networks). Episode e of
every seed starts from `env_seed + e` (the authors evaluate with seeds 12345 + i) and the attack's randomness
at step t is `fold_in(key(attack_seed), t)`, so a rerun gives the same returns. Under attack the largest
perturbation actually applied is measured at every step and checked against eps.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from orad.attacks import AttackConfig, get_attack, make_attack, threat
from orad.envs import make_env
from orad.errors import ConfigError, PolicyError
from orad.faults import kill_point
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
    attack: str = "clean"
    eps: float = 0.0
    max_perturbation: float = 0.0  # largest |s~ - s|_inf applied, normalized units (checked <= eps)
    divergence: str = ""  # for the actor attack: what it maximized (gaussian_kl or squared_distance)
    threat_model: str = "linf"  # attacks/threat.py; max_perturbation and eps are in its units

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
            "attack": self.attack,
            "eps": self.eps,
            "max_perturbation": self.max_perturbation,
            "threat_model": self.threat_model,
            **({"divergence": self.divergence} if self.divergence else {}),
            "per_seed": [
                {"seed": s, "return_mean": float(r.mean()), "normalized_mean": float(n.mean()),
                 "length_mean": float(l.mean())}
                for s, r, n, l in zip(self.seeds, self.returns, self.normalized, self.lengths)
            ],
            "returns": self.returns.tolist(),
            "normalized": self.normalized.tolist(),
            "lengths": self.lengths.tolist(),
        }


def action_key(t) -> jax.Array:
    """The key of step t's action sampling (BCQ); the same with and without attack, so clean and attacked
    runs of a stochastic selector differ only by the attack. Traceable: the steps below fold t in on device."""
    return jax.random.fold_in(jax.random.key(DEFAULT_ENV_SEED), t)


def attacked_actor(policy: Policy, attack: str, config: AttackConfig, attack_seed: int = 0,
                   auxiliary=None):
    """A function (raw obs (S, E, o), t) -> (actions, max perturbation) applying `attack` before the actor
    ("clean": none) in the coordinates of the config's threat model. One jitted call per time step: the step's keys are folded in on device, as host-side
    `fold_in` calls cost about as much as a small batched actor step.

    `auxiliary` is (its model function, its params with a leading seed axis) for an attack that needs an
    auxiliary model (the robust critic's Q_R: `orad.attacks.Auxiliary`).
    """
    params = {"actor": policy.actor_params, "critic": policy.critic_params}
    threat.check(config.threat_model, attack)
    scale = threat.coordinate_scale(config.threat_model, policy.obs_std)  # z = s_norm * scale: the attack's space
    if attack == "clean":
        attack_fn = lambda params, z, key: z  # noqa: E731
    elif config.threat_model == "gaussian_raw":
        attack_fn = threat.gaussian_noise(config.eps)
    else:
        lower, upper = policy.obs_bounds_normalized if config.clip_to_data_range else (None, None)
        needs = get_attack(attack).auxiliary
        model_fn, model_params = auxiliary if auxiliary is not None and needs is not None else (None, None)
        model = threat.in_coordinates(policy.attack_model(robust_q=model_fn), scale)
        attack_fn = make_attack(attack, model, config, jnp.asarray(lower * scale) if lower is not None else None,
                                jnp.asarray(upper * scale) if upper is not None else None)
        if model_params is not None:
            params[needs.name] = model_params

    @jax.jit
    def step(params, raw_obs, t):
        obs = (raw_obs - policy.obs_mean) / policy.obs_std
        attack_key = jax.random.fold_in(jax.random.key(attack_seed), t)
        z = obs * scale
        perturbed_z = jax.vmap(attack_fn)(params, z, jax.random.split(attack_key, obs.shape[0]))
        actions = jax.vmap(policy.act_normalized)(params["actor"], perturbed_z / scale,
                                                  jax.random.split(action_key(t), obs.shape[0]))
        return actions, jnp.abs(perturbed_z - z).max()

    def act(raw_obs: np.ndarray, t: int):
        actions, deviation = jax.device_get(step(params, jnp.asarray(raw_obs), t))
        return actions, float(deviation)

    return act


def evaluate(policy: Policy, episodes: int = 10, env_seed: int = DEFAULT_ENV_SEED, max_steps: int | None = None,
             reference: str = "d4rl", attack: str = "clean", attack_config: AttackConfig | None = None,
             attack_seed: int = 0, auxiliary=None) -> EvalResult:
    """Run `episodes` episodes per seed of `policy`; raw returns and scores normalized against `reference`
    ("d4rl": D4RL's constants, comparable with the paper; "v5": the zoo's own v5 random/expert returns)."""
    if not isinstance(episodes, int) or episodes <= 0:
        raise ConfigError(f"--episodes must be a positive integer (got {episodes!r})")
    if not isinstance(env_seed, int) or env_seed < 0:
        raise ConfigError(f"--env-seed must be a non-negative integer (got {env_seed!r})")
    spec = policy.env
    reference_returns(spec, reference)  # fail early on an unknown reference or a missing zoo entry
    attack_config = (attack_config or AttackConfig()).validate()
    act = attacked_actor(policy, attack, attack_config, attack_seed, auxiliary)
    max_perturbation = 0.0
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
    for t in range(horizon):
        kill_point("evaluation.step")
        actions, deviation = act(obs, t)  # finished episodes keep their last obs: fixed shapes, one compile
        max_perturbation = max(max_perturbation, deviation)
        if not np.isfinite(actions[alive]).all():  # MuJoCo would step on NaN and return garbage returns
            s, e = np.argwhere(~np.isfinite(actions).all(-1) & alive)[0]
            raise PolicyError(f"the policy's action is NaN or infinite at step {t} of episode {e} (seed index {s}, "
                              f"attack {attack}); no scores are reported")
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
    ball = attack_config.threat_model not in threat.BALL_FREE
    if ball and max_perturbation > attack_config.eps + 1e-5:  # the threat model is checked, not assumed
        raise AssertionError(f"attack {attack} left the eps-ball: |s~ - s| = {max_perturbation} > {attack_config.eps}")
    return EvalResult(spec.name, policy.seeds, returns, lengths, normalized_score(spec, returns, reference), reference,
                      attack, attack_config.eps if attack != "clean" else 0.0, max_perturbation,
                      policy.algo.actor_divergence if attack == "actor" else "", attack_config.threat_model)
