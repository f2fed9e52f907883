"""A policy evaluated clean and under attacks over eps values: the report `orad attack` prints and saves.

The same for every policy: an orad run (`orad.load_policy`) or one imported from another library
(orad.external_policy). Auxiliary models the attacks need (Q_R) are fitted once per policy and cached in
`work_dir` (a run directory, or the folder `orad attack --policy --out` names); the report is written to
`work_dir/attacks/`.
"""

from __future__ import annotations

from pathlib import Path

from orad import fileio
from orad.attacks import AttackConfig, check_supported, get_attack, threat
from orad.evaluation import DEFAULT_ENV_SEED, evaluate
from orad.policy import Policy


def attack_report(policy: Policy, work_dir: str | Path, attacks: tuple[str, ...], eps_values: tuple[float, ...],
                  *, steps: int = 5, step_size: float = 0.01, clip_to_data_range: bool = True,
                  threat_model: str = "linf", episodes: int = 10, env_seed: int = DEFAULT_ENV_SEED,
                  attack_seed: int = 0, reference: str = "d4rl", auxiliary_settings: dict | None = None,
                  log=lambda _: None, source: dict | None = None) -> dict:
    """Every attack at every eps (clean once), each row an `EvalResult.summary()` plus `change_vs_clean`.

    `auxiliary_settings` maps an auxiliary model's name (Q_R: "robust_critic") to its settings (defaults
    otherwise); `source` is recorded at the top of the report (what was attacked)."""
    configs = [AttackConfig(eps=eps, steps=steps, step_size=step_size, clip_to_data_range=clip_to_data_range,
                            threat_model=threat_model).validate() for eps in eps_values]
    for name in attacks:
        threat.check(threat_model, name)
    check_supported(attacks, policy.attack_model())  # before any rollout or fit: name what the policy lacks
    needs_of = {n: get_attack(n).auxiliary for n in attacks if n != "clean"}
    fitted, fit_records = {}, {}  # each auxiliary model fitted once (and cached in work_dir)
    for needs in {a for a in needs_of.values() if a is not None}:
        aux_config = (auxiliary_settings or {}).get(needs.name) or needs.settings()()
        aux_config.validate(policy.env.max_episode_steps)
        params, info = needs.fit(policy, work_dir, aux_config, seed=attack_seed, log=log)
        fitted[needs.name] = (needs.model_fn(aux_config), params)
        fit_records[f"{needs.name}_fit"] = needs.describe(info, policy.seeds)
    rows: list[dict] = []
    for config in configs:
        for name in attacks:
            if name == "clean" and any(r["attack"] == "clean" for r in rows):
                continue  # clean does not depend on eps
            result = evaluate(policy, episodes=episodes, env_seed=env_seed, reference=reference, attack=name,
                              attack_config=config, attack_seed=attack_seed,
                              auxiliary=fitted[needs_of[name].name] if needs_of.get(name) else None)
            rows.append(result.summary())
            log(f"{name:>15} eps {rows[-1]['eps']:<5g} normalized {rows[-1]['normalized_mean']:7.2f} "
                f"+- {rows[-1]['normalized_std']:.2f}")
    clean = next((r["normalized_mean"] for r in rows if r["attack"] == "clean"), None)
    for r in rows:
        r["change_vs_clean"] = (r["normalized_mean"] - clean) / abs(clean) if clean else None
    report = {**(source or {}), "env": policy.env.name, "episodes": episodes, "env_seed": env_seed,
              "attack_seed": attack_seed, "pgd_steps": steps, "step_size": step_size, "threat_model": threat_model,
              "reference": reference, "actor_divergence": policy.algo.actor_divergence, "results": rows,
              **fit_records}
    tag = "_".join(attacks) + "_eps" + "_".join(f"{e:g}" for e in eps_values)
    tag += "" if threat_model == "linf" else f"_{threat_model}"
    fileio.write_json(Path(work_dir).expanduser() / "attacks" / f"{tag}_{episodes}ep.json", report)
    return report


def format_report(report: dict, policy: Policy) -> str:
    """The table `orad attack` prints."""
    units = {"linf": "", "linf_raw": "; eps in raw units", "gaussian_raw": "; Gaussian noise of raw scale eps"}
    lines = [f"{policy.env.gym_id}: {report['episodes']} episodes x {len(policy.seeds)} seed(s), PGD "
             f"{report['pgd_steps']} steps of {report['step_size']:g}; normalized against {report['reference']}"
             + units[report["threat_model"]],
             f"{'attack':>24} {'eps':>6} {'return':>9} {'normalized':>11} {'+- std':>7} {'vs clean':>9}"]
    for r in report["results"]:
        change = f"{100 * r['change_vs_clean']:+.0f}%" if r["change_vs_clean"] is not None else "-"
        lines.append(f"{r['attack']:>24} {r['eps']:>6g} {r['return_mean']:>9.1f} {r['normalized_mean']:>11.2f} "
                     f"{r['normalized_std']:>7.2f} {change:>9}")
    if any(r["attack"] == "actor" for r in report["results"]):
        lines.append(f"actor attack maximizes: {report['actor_divergence']}")
    for record_name, record in report.items():  # each auxiliary model's fit, one line per seed
        if record_name.endswith("_fit") and isinstance(record, dict):
            for row in record.get("per_seed", []):
                values = ", ".join(f"{k} {v:.3g}" for k, v in row.items() if k != "seed" and isinstance(v, float))
                lines.append(f"{record_name} seed {row['seed']}: {values}")
    return "\n".join(lines)


def attack_policy(act, env: str, *, q=None, dataset: str | None = None, obs_stats: str | Path | None = None,
                  policy_input: str = "raw", black_box: bool = False, out: str | Path | None = None,
                  attacks: tuple[str, ...] | str = ("clean", "random", "actor"), eps=(0.05,), **options) -> dict:
    """Attack a policy from another library, as `orad attack --policy` does.

    `act`: an ONNX file's path, a JAX function obs (B, o) -> action (B, a) (every attack), or with
    `black_box=True` a numpy callable, e.g. a torch module's forward (the attacks with `needs_gradient` False:
    random and the sampling attacks); `q(obs, action)` likewise adds the attacks on Q. `dataset` (a name or
    file) or `obs_stats` (JSON) defines the ball; `policy_input` says whether the model takes raw or normalized observations.
    `options` are attack_report's (episodes, steps, step_size, threat_model, ...). Returns the report dict; Q_R and
    the report are kept in `out` (default orad-attacks/NAME-IDENTITY)."""
    from orad import external_policy
    from orad.attacks import parse_attacks
    from orad.envs import get_env

    spec = get_env(env)
    stats = external_policy.observation_stats(spec, dataset, obs_stats)
    if isinstance(act, (str, Path)):
        if q is not None and not isinstance(q, (str, Path)):
            raise ValueError("with an ONNX policy file, give the critic as an ONNX file too")
        policy = external_policy.from_onnx(act, spec, stats, q, policy_input)
        name, source = Path(act).stem, {"policy": str(act), "critic": None if q is None else str(q)}
    else:
        policy = external_policy.from_functions(act, spec, stats, q, policy_input=policy_input, black_box=black_box,
                                                title=getattr(act, "__name__", "callable"))
        name, source = getattr(act, "__name__", "callable"), {"policy": repr(act), "black_box": black_box}
    identity = external_policy.policy_identity(policy, stats)
    source.update(policy_input=policy_input, observation_stats=stats.source, policy_identity=identity)
    work_dir = external_policy.claim_work_dir(out or Path("orad-attacks") / f"{name}-{identity[:8]}", identity,
                                              source)
    names = parse_attacks(attacks) if isinstance(attacks, str) else tuple(attacks)
    eps_values = (eps,) if isinstance(eps, (int, float)) else tuple(eps)
    return attack_report(policy, work_dir, names, eps_values, source=source, **options)
