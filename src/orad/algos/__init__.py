"""The registry of offline RL algorithms.

An algorithm is a module of pure functions over its own state pytree; `Algorithm` names them so the training
loop, checkpoints and evaluation can treat every algorithm alike. Adding one is a new module and a line here.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from orad.algos import td3bc
from orad.errors import ConfigError


@dataclass(frozen=True)
class Algorithm:
    name: str
    config_cls: type
    init: Callable[..., Any]  # (config, key, obs_dim, act_dim) -> state
    update: Callable[..., Any]  # (config, state, data: Transition) -> (state, metrics); pure, jittable
    act: Callable[..., Any]  # (config, actor_params, normalized_obs) -> action
    actor_params: Callable[[Any], Any]  # state -> the parameters `act` needs
    critic_params: Callable[[Any], Any]  # state -> the parameters `q_value` needs
    q_value: Callable[..., Any]  # (config, critic_params, normalized_obs, action) -> Q (B,); what attacks target
    steps_per_update: Callable[[Any], int]  # gradient steps one `update` call performs


ALGORITHMS: dict[str, Algorithm] = {
    "td3bc": Algorithm(
        name="td3bc",
        config_cls=td3bc.TD3BCConfig,
        init=td3bc.init,
        update=td3bc.update,
        act=td3bc.act,
        actor_params=lambda state: state.actor,
        critic_params=lambda state: state.critic,
        q_value=td3bc.q_value,
        steps_per_update=td3bc.steps_per_update,
    ),
}


def get_algorithm(name: str) -> Algorithm:
    key = name.strip().lower().replace("+", "").replace("-", "").replace("_", "")
    if key not in ALGORITHMS:
        raise ConfigError(f"unknown algorithm {name!r}; valid algorithms: {', '.join(sorted(ALGORITHMS))}")
    return ALGORITHMS[key]
