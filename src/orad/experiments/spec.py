"""Experiment specs: a TOML grid of training runs and the evaluations of each, validated before anything runs.

    name = "smoke"
    [train]
    algos = ["td3bc"]                      # td3bc, cql, bcq
    datasets = ["hopper-medium-replay"]    # names of `orad data list` (built on first use) or paths
    defenses = ["none", "critic", "actor"]
    training_attacks = ["default"]         # per defended run; "default": critic for the critic defense, actor for the actor one
    lambdas = [1.0]                        # per defended run
    # optional, for defended runs (defaults: the authors' code's conventions, see orad.defenses):
    # critic_reduce = "mean"   clean_target = "fixed"   actor_divergence = "auto"
    seeds = [0, 1]
    steps = 2000
    [eval]
    attacks = ["clean", "random", "critic", "actor"]
    eps = [0.05]
    episodes = 5
    pgd_steps = 5
    step_size = "eps/steps"                # PGD step: a number, or eps / pgd_steps (the default; 0.01 at 0.05)
    curve_every = 1000                     # learning curve: a clean evaluation every N steps (0: none)
    curve_episodes = 5
    [eval.robust_critic]                   # optional: Q_R's fit (orad.robust_critic.RobustCriticConfig;
    fit_steps = 20000                      # default: the authors' 150k TD steps on the paper's 10k transitions)

The grid is algos x datasets x (none + defenses x training attacks x lambdas) x seeds; an undefended run has
no attack or lambda. Several grids are written as an array of tables, `[[train]]`, and their union is run
(the paper's preset: all three algorithms undefended on walker2d, plus TD3+BC's defense grid). Every training run is then evaluated under attacks x eps (clean once). A `TrainJob` is
one (configuration, seed), identified by the hash of its settings, so the same spec always yields the same
jobs and a results store can tell finished work from new work.
"""

from __future__ import annotations

import hashlib
import json
import tomllib
from dataclasses import asdict, dataclass
from pathlib import Path

from orad.algos import ALGORITHMS, get_algorithm
from orad.attacks import ATTACKS, AUXILIARIES, REGISTRY
from orad.defenses import CONVENTIONS, DEFAULT_ATTACK, DEFENSES, LEGACY_CONVENTIONS, TRAINING_ATTACKS
from orad.errors import ConfigError

TRAIN_KEYS = {"algos", "datasets", "defenses", "training_attacks", "lambdas", "seeds", "steps", *CONVENTIONS}
SCALED_STEP = "eps/steps"  # the paper's 0.01 at eps 0.05 with 5 steps, scaled with the radius
EVAL_KEYS = {"attacks", "eps", "episodes", "pgd_steps", "step_size", "curve_every", "curve_episodes", *AUXILIARIES}


@dataclass(frozen=True)
class TrainJob:
    algo: str
    dataset: str
    defense: str
    training_attack: str  # "" without a defense
    lam: float  # 0 without a defense
    seed: int
    steps: int
    # The defense conventions (orad.defenses.CONVENTIONS; they mean nothing without a defense). A store row
    # written by orad <= 0.2 lacks them: `from_stored` reads it with the conventions that version used.
    critic_reduce: str = CONVENTIONS["critic_reduce"][0]
    clean_target: str = CONVENTIONS["clean_target"][0]
    actor_divergence: str = CONVENTIONS["actor_divergence"][0]

    @classmethod
    def from_stored(cls, config: dict) -> TrainJob:
        """The job of a store row's config (a defended job stored without conventions ran orad 0.2's)."""
        return cls(**({**LEGACY_CONVENTIONS, **config} if config.get("defense", "none") != "none" else config))

    @property
    def key(self) -> str:
        """Stable id of this job: the hash of its settings. A convention enters the hash only for a defended
        job and where it differs from what orad <= 0.2 did, so the keys of that version's runs are unchanged."""
        settings = {k: v for k, v in asdict(self).items()
                    if not (k in CONVENTIONS and (self.defense == "none" or v == LEGACY_CONVENTIONS[k]))}
        return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:16]

    @property
    def conventions(self) -> dict[str, str]:
        """The defense conventions this job trains with (empty without a defense)."""
        return {} if self.defense == "none" else {k: getattr(self, k) for k in CONVENTIONS}

    @property
    def group(self) -> tuple:
        """What jobs share when they can train as one vmapped program: everything but seed and lambda."""
        return (self.algo, self.dataset, self.defense, self.training_attack, self.steps,
                tuple(self.conventions.values()))

    @property
    def label(self) -> str:
        defense = "" if self.defense == "none" else f"+{self.defense}({self.training_attack},{self.lam:g})"
        return f"{self.algo}{defense}/{self.dataset}/seed{self.seed}"


# What an evaluation stored by orad <= 0.2 (whose protocol lacks these fields) was made with: the squared action
# distance for every actor attack, and a Q_R whose smoothness term was identically zero (see robust_critic.py).
LEGACY_PROTOCOL = {"actor": {"divergence": "squared_distance"}, "robust_critic": {"q_r": "v0.2-unsmoothed"}}


# Protocol fields that only describe what another field already decides (the Q_R fit in words beside its key):
# two protocols that differ only in these are the same protocol.
DESCRIPTIVE = {f"{a.protocol_key}_fit" for a in AUXILIARIES.values()}


def canonical_protocol(attack: str, protocol: str) -> str:
    """A stored protocol in today's terms (legacy fields filled in, keys sorted), for comparing two of them."""
    try:
        settings = json.loads(protocol) if protocol else {}
    except ValueError:
        return protocol
    if not isinstance(settings, dict):
        return protocol
    settings = {k: v for k, v in settings.items() if k not in DESCRIPTIVE}
    return json.dumps({**LEGACY_PROTOCOL.get(attack, {}), **settings}, sort_keys=True)


@dataclass(frozen=True)
class EvalSettings:
    attacks: tuple[str, ...]
    eps: tuple[float, ...]
    episodes: int
    pgd_steps: int
    step_size: float | None  # None: eps / pgd_steps, so PGD can reach the whole ball at every radius

    def step_size_at(self, eps: float) -> float:
        return self.step_size if self.step_size is not None else eps / self.pgd_steps

    def protocol(self, attack: str, algo: str | None = None) -> str:
        """How an evaluation under `attack` is made (stored with it: other settings mean evaluating again).
        The actor attack names the divergence it maximizes for `algo`; the robust critic attack names the
        Q_R fit (settings and fit version, robust_critic.RobustCriticConfig.key)."""
        if attack == "clean":
            return json.dumps({"episodes": self.episodes})
        settings = {"episodes": self.episodes, "pgd_steps": self.pgd_steps,
                    "step_size": "eps/steps" if self.step_size is None else self.step_size}
        if attack == "actor" and algo is not None:
            settings["divergence"] = get_algorithm(algo).actor_divergence
        needs = REGISTRY[attack].auxiliary
        if needs is not None:  # the robust critic's Q_R: its settings and fit version, and the fit in words
            config = self.auxiliary_config(needs)
            settings[needs.protocol_key] = needs.protocol(config)
            settings[f"{needs.protocol_key}_fit"] = needs.summary(config)
        return json.dumps(settings)

    curve_every: int = 0  # gradient steps between the clean evaluations of the learning curve (0: none)
    curve_episodes: int = 5
    auxiliaries: tuple = ()  # ((auxiliary name, ((setting, value), ...)), ...): the [eval.<name>] tables

    def auxiliary_config(self, needs):
        """The settings of the auxiliary model `needs` (an attacks.common.Auxiliary) this spec fits: its
        defaults, changed by the spec's [eval.<name>] table."""
        changes = dict(self.auxiliaries).get(needs.name, ())  # ((setting, value), ...)
        return needs.settings()(**dict(changes))


@dataclass(frozen=True)
class ExperimentSpec:
    name: str
    jobs: tuple[TrainJob, ...]
    evaluation: EvalSettings

    @property
    def evaluations(self) -> tuple[tuple[str, float], ...]:
        """(attack, eps) pairs every run is evaluated under; clean once, at eps 0."""
        pairs = [("clean", 0.0)] if "clean" in self.evaluation.attacks else []
        pairs += [(a, e) for a in self.evaluation.attacks if a != "clean" for e in self.evaluation.eps]
        return tuple(pairs)


def _list(section: dict, key: str, kind, where: str, allowed=None) -> tuple:
    value = section.get(key)
    if not isinstance(value, list) or not value:
        raise ConfigError(f"{where}: [{key}] must be a non-empty list (got {value!r})")
    out = []
    for item in value:
        if kind is float and isinstance(item, int) and not isinstance(item, bool):
            item = float(item)
        if not isinstance(item, kind) or isinstance(item, bool):
            raise ConfigError(f"{where}: {key} holds {item!r}; expected {kind.__name__}s")
        if allowed is not None and item not in allowed:
            raise ConfigError(f"{where}: unknown {key[:-1] if key.endswith('s') else key} {item!r}; valid: "
                              f"{', '.join(allowed)}")
        out.append(item)
    if len(set(out)) != len(out):
        raise ConfigError(f"{where}: {key} has repeats ({value!r})")
    return tuple(out)


def _positive_int(section: dict, key: str, where: str) -> int:
    value = section.get(key)
    if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
        raise ConfigError(f"{where}: {key} must be a positive integer (got {value!r})")
    return value


def _non_negative(values, key: str, where: str) -> None:
    for v in values:
        if not v >= 0 or v == float("inf"):
            raise ConfigError(f"{where}: {key} must be non-negative numbers (got {v!r})")


def _train_jobs(train: dict, where: str) -> list[TrainJob]:
    extra = set(train) - TRAIN_KEYS
    if extra:
        raise ConfigError(f"{where}: unknown key(s) in [train]: {', '.join(sorted(extra))}; "
                          f"valid: {', '.join(sorted(TRAIN_KEYS))}")
    algos = _list(train, "algos", str, where, tuple(ALGORITHMS))
    datasets = _list(train, "datasets", str, where)
    defenses = _list(train, "defenses", str, where, DEFENSES)
    defended = [d for d in defenses if d != "none"]
    attacks = _list(train, "training_attacks", str, where, ("default", *TRAINING_ATTACKS)) if defended else ()
    lambdas = _list(train, "lambdas", float, where) if defended else ()
    _non_negative(lambdas, "lambdas", where)
    seeds = _list(train, "seeds", int, where)
    _non_negative(seeds, "seeds", where)
    steps = _positive_int(train, "steps", where)
    conventions = {}
    for name, allowed in CONVENTIONS.items():
        value = train.get(name, allowed[0])
        if value not in allowed:
            raise ConfigError(f"{where}: {name} must be {' or '.join(repr(a) for a in allowed)} (got {value!r})")
        conventions[name] = value
    for algo in algos:  # training runs whole updates: steps is a multiple of each algorithm's steps per update
        per_update = get_algorithm(algo).steps_per_update(get_algorithm(algo).config_cls())
        if steps % per_update:
            raise ConfigError(f"{where}: steps must be a multiple of {per_update} ({algo} does {per_update} "
                              f"critic steps per update; got {steps})")
    jobs = []
    for algo in algos:
        for dataset in datasets:
            variants = [("none", "", 0.0)] if "none" in defenses else []
            for defense in defended:
                for attack in attacks:
                    for lam in lambdas:
                        variants.append((defense, DEFAULT_ATTACK[defense] if attack == "default" else attack, lam))
            for defense, attack, lam in dict.fromkeys(variants):  # "default" may repeat an explicit attack
                used = conventions if defense != "none" else {}
                for seed in seeds:
                    jobs.append(TrainJob(algo, dataset, defense, attack, lam, seed, steps, **used))
    return jobs


def parse(text: str, where: str = "<spec>") -> ExperimentSpec:
    """An `ExperimentSpec` from TOML text; every problem is one `ConfigError` naming the key."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{where}: not valid TOML ({err})") from None
    unknown = set(raw) - {"name", "train", "eval"}
    if unknown:
        raise ConfigError(f"{where}: unknown top-level key(s) {', '.join(sorted(unknown))}; valid: name, train, eval")
    name = raw.get("name", Path(where).stem)
    if not isinstance(name, str) or not name:
        raise ConfigError(f"{where}: name must be a non-empty string")
    train, evaluation = raw.get("train"), raw.get("eval")
    blocks = train if isinstance(train, list) else [train]
    if not blocks or not all(isinstance(b, dict) for b in blocks) or not isinstance(evaluation, dict):
        raise ConfigError(f"{where}: needs a [train] table (or [[train]] tables) and an [eval] table")
    extra = set(evaluation) - EVAL_KEYS
    if extra:
        raise ConfigError(f"{where}: unknown key(s) in [eval]: {', '.join(sorted(extra))}; "
                          f"valid: {', '.join(sorted(EVAL_KEYS))}")
    jobs = list(dict.fromkeys(job for block in blocks for job in _train_jobs(block, where)))

    eval_attacks = _list(evaluation, "attacks", str, where, ("clean", *ATTACKS))
    eps = _list(evaluation, "eps", float, where) if any(a != "clean" for a in eval_attacks) else (0.0,)
    _non_negative(eps, "eps", where)
    step_size = evaluation.get("step_size", SCALED_STEP)
    if step_size != SCALED_STEP and (not isinstance(step_size, (int, float)) or isinstance(step_size, bool)
                                     or not 0 <= step_size < float("inf")):
        raise ConfigError(f"{where}: step_size must be a non-negative number or \"{SCALED_STEP}\" (got {step_size!r})")
    curve_every = evaluation.get("curve_every", 0)
    if not isinstance(curve_every, int) or isinstance(curve_every, bool) or curve_every < 0:
        raise ConfigError(f"{where}: curve_every must be a non-negative integer (got {curve_every!r})")
    if curve_every % 1000:
        raise ConfigError(f"{where}: curve_every must be a multiple of 1000 (got {curve_every})")
    settings = EvalSettings(eval_attacks, eps, _positive_int(evaluation, "episodes", where),
                            _positive_int({"pgd_steps": evaluation.get("pgd_steps", 5)}, "pgd_steps", where),
                            None if step_size == SCALED_STEP else float(step_size), curve_every,
                            _positive_int({"curve_episodes": evaluation.get("curve_episodes", 5)}, "curve_episodes",
                                          where), _auxiliaries(evaluation, eval_attacks, where))
    return ExperimentSpec(name, tuple(jobs), settings)


def _auxiliaries(evaluation: dict, attacks: tuple[str, ...], where: str) -> tuple:
    """The [eval.<auxiliary>] tables (e.g. [eval.robust_critic] fit_steps = 20000), checked against the settings
    of that auxiliary model; a table for a model no evaluated attack needs is refused (it would change nothing)."""
    from orad.config_file import section

    used = {REGISTRY[a].auxiliary.name for a in attacks if a != "clean" and REGISTRY[a].auxiliary is not None}
    out = []
    for name, needs in sorted(AUXILIARIES.items()):
        if name not in evaluation:
            continue
        if name not in used:
            raise ConfigError(f"{where}: [eval.{name}] is given but no attack in [eval] attacks uses it")
        values = section(evaluation[name], needs.settings(), where, f"eval.{name}", "")
        try:
            needs.settings()(**values).validate(max_episode_steps=10**9)  # the episode bound is checked per env
        except ConfigError as err:
            raise ConfigError(f"{where}: [eval.{name}]: {err}") from None
        out.append((name, tuple(sorted(values.items()))))
    return tuple(out)


PRESETS = Path(__file__).resolve().parent / "presets"


def load(path_or_preset: str) -> ExperimentSpec:
    """A spec from a TOML file, or a preset by name (paper, paper-cpu, quick, smoke)."""
    path = Path(path_or_preset)
    if not path.suffix and (PRESETS / f"{path_or_preset}.toml").is_file():
        path = PRESETS / f"{path_or_preset}.toml"
    if not path.is_file():
        presets = ", ".join(sorted(p.stem for p in PRESETS.glob("*.toml")))
        raise ConfigError(f"{path_or_preset}: no such spec file or preset (presets: {presets})")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"{path}: unreadable spec ({err})") from None
    return parse(text, str(path))
