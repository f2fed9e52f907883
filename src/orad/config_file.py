"""Runs described in a file: `orad train --config FILE` (TOML or YAML), and the resolved config every run writes.

    # td3bc-hopper-expert.toml
    dataset = "hopper-expert"
    algo = "td3bc"
    steps = 500000
    seeds = [0, 1, 2, 3, 4]
    log = ["tensorboard"]        # trackers (optional; orad.tracking)

    [defense]                    # optional: the DefenseConfig fields, as --defense-* flags name them
    kind = "actor"
    lam = 1.0

    [td3bc]                      # optional: hyperparameters of the algorithm `algo` names
    alpha = 2.5

Keys are the long options of `orad train` with '_' for '-' (`checkpoint_every` for --checkpoint-every, `[defense]
eps` for --defense-eps, `[cql] n_actions` for --cql-n-actions); flags given on the command line override the file.
`out` may be given in the file; the written config leaves it out, so a run's config.toml can start a copy
anywhere. Each run writes RUN/config.toml (config.yaml when it was started from YAML) with every setting
resolved (defaults filled in), and `orad train --config RUN/config.toml --out OTHER` trains the same run.
"""

from __future__ import annotations

import dataclasses
import os
import tomllib
import typing
from pathlib import Path
from typing import Any

from orad.errors import ConfigError
from orad.options import field_types

FORMATS = {".toml": "toml", ".yaml": "yaml", ".yml": "yaml"}
# Shipped configs, by name (`orad train --config td3bc-actor-defense/hopper-expert`): the paper's runs.
PRESETS = Path(__file__).parent / "configs"
_RUN_KEYS = ("seed", "out", "log", "wandb_project")  # top-level keys that are not TrainConfig fields


def file_format(path: str | os.PathLike) -> str:
    suffix = locate(path).suffix.lower()
    if suffix not in FORMATS:
        raise ConfigError(f"--config {path}: expected a .toml, .yaml or .yml file")
    return FORMATS[suffix]


def locate(path: str | os.PathLike) -> Path:
    """A config file's path: the file itself, or a shipped preset's name (PRESETS/NAME.toml)."""
    given = Path(path).expanduser()
    preset = PRESETS / f"{path}.toml"
    return preset if not given.exists() and given.suffix == "" and preset.is_file() else given


def read(path: str | os.PathLike) -> dict:
    """The file's contents as a dict; a missing file or bad syntax is a ConfigError naming the file."""
    path = locate(path)
    fmt = file_format(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(f"--config {path}: no such file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"--config {path}: unreadable ({err})") from None
    try:
        if fmt == "toml":
            data = tomllib.loads(text)
        else:
            import yaml

            data = yaml.safe_load(text) or {}
    except Exception as err:  # tomllib.TOMLDecodeError, yaml.YAMLError: the message has the line
        raise ConfigError(f"--config {path}: not valid {fmt.upper()} ({err})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"--config {path}: expected a table of settings at the top level")
    return data


def train_options(path: str | os.PathLike) -> dict[str, Any]:
    """The file's settings as `orad train`'s argparse destinations -> checked values."""
    from orad.algos import ALGORITHMS
    from orad.defenses import DefenseConfig
    from orad.training import TrainConfig

    data = read(path)
    where = f"--config {locate(path)}"
    top = {f.name for f in dataclasses.fields(TrainConfig)} - {"algo_config", "defense"}
    types = field_types(TrainConfig)
    options: dict[str, Any] = {}
    algo = data.get("algo", "td3bc")
    for key, value in data.items():
        if key == "defense":
            options.update(section(value, DefenseConfig, where, "defense", "defense_"))
        elif key in ALGORITHMS:
            if key != algo:
                raise ConfigError(f"{where}: [{key}] holds {key}'s hyperparameters, but algo is {algo!r}")
            options.update(section(value, ALGORITHMS[key].config_cls, where, key, f"algo.{key}."))
        elif key in top:
            options[key] = _checked(value, types[key], where, key)
        elif key == "seed":
            options["seed"] = _checked(value, int, where, key)
        elif key in ("out", "wandb_project"):
            options[key] = _checked(value, str, where, key)
        elif key == "log":
            options["log"] = _tracker_list(value, where)
        else:
            valid = sorted(top | set(_RUN_KEYS) | {"defense"} | set(ALGORITHMS))
            raise ConfigError(f"{where}: unknown key {key!r}; valid keys: {', '.join(valid)}")
    if "seed" in options and "seeds" in options:
        raise ConfigError(f"{where}: give seed or seeds, not both")
    return options


def section(value, cls: type, where: str, name: str, dest_prefix: str) -> dict[str, Any]:
    """The table `[name]` of settings of the config dataclass `cls`, checked against its fields and their types,
    as {dest_prefix + field: value}."""
    if not isinstance(value, dict):
        raise ConfigError(f"{where}: [{name}] must be a table of settings (got {value!r})")
    types = field_types(cls)
    fields = {f.name for f in dataclasses.fields(cls)}
    out = {}
    for key, item in value.items():
        if key not in fields:
            raise ConfigError(f"{where}: [{name}] has no setting {key!r}; valid: {', '.join(sorted(fields))}")
        out[dest_prefix + key] = _checked(item, types[key], where, f"[{name}] {key}")
    return out


def _checked(value, kind, where: str, key: str):
    """`value` as the field type `kind` (int, float, str, or a tuple of ints), else a ConfigError."""
    if typing.get_origin(kind) is tuple:
        if not isinstance(value, list) or not value or any(type(v) is not int for v in value):
            raise ConfigError(f"{where}: {key} must be a non-empty list of integers (got {value!r})")
        return tuple(value)
    if kind is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if kind in (int, str) and isinstance(value, kind) and not isinstance(value, bool):
        return value
    expected = {int: "an integer", float: "a number", str: "a string"}.get(kind, str(kind))
    raise ConfigError(f"{where}: {key} must be {expected} (got {value!r})")


def _tracker_list(value, where: str) -> tuple[str, ...]:
    from orad.tracking import KINDS

    items = [value] if isinstance(value, str) else value
    if not isinstance(items, list) or any(not isinstance(v, str) for v in items):
        raise ConfigError(f"{where}: log must be a list of trackers ({', '.join(KINDS)}), got {value!r}")
    unknown = [v for v in items if v not in KINDS]
    if unknown:
        raise ConfigError(f"{where}: log: unknown tracker {unknown[0]!r}; choose from {', '.join(KINDS)}")
    return tuple(items)


# ---- the resolved config a run writes -------------------------------------------------------------------

def resolved(config, algo_config, tracking=None) -> dict:
    """Every setting of a run (TrainConfig with its algorithm's and defense's fields filled in), as the file
    format writes it: lists for tuples, the defense's conventions only when there is a defense."""
    from orad.training import TrainConfig

    def plain(value):
        return list(value) if isinstance(value, tuple) else value

    data = {f.name: plain(getattr(config, f.name)) for f in dataclasses.fields(TrainConfig)
            if f.name not in ("algo_config", "defense")}
    if tracking is not None and tracking.active:
        data["log"] = list(tracking.kinds)
        if "wandb" in tracking.kinds:
            data["wandb_project"] = tracking.project
    defense = config.resolved_defense
    data["defense"] = ({"kind": "none"} if defense.kind == "none" else
                       {f.name: plain(getattr(defense, f.name)) for f in dataclasses.fields(defense)})
    data[config.algo] = {f.name: plain(getattr(algo_config, f.name)) for f in dataclasses.fields(algo_config)}
    return data


RUN_HEADER = "# orad run config: `orad train --config THIS_FILE --out RUN_DIR` trains this run again\n"


def dumps(data: dict, fmt: str, header: str = RUN_HEADER) -> str:
    if fmt == "toml":
        import tomli_w

        return header + tomli_w.dumps(data)
    import yaml

    return header + yaml.safe_dump(data, sort_keys=False)


def write(path: str | os.PathLike, data: dict, fmt: str) -> None:
    from orad import fileio

    fileio.write_bytes(path, dumps(data, fmt).encode())


# ---- the shipped presets: the paper's runs as config files -----------------------------------------------

def paper_presets() -> dict[str, str]:
    """PRESETS-relative path -> text of one config per training run of the `paper` sweep preset (seed 0's
    job, with the paper's five seeds) at lambda 1, the default orad's fidelity work settled on (the paper
    searches 0.1-10; `--defense-lam` changes it). Written by `python -m orad.config_file`."""
    from orad.algos import get_algorithm
    from orad.defenses import DefenseConfig
    from orad.experiments import spec as spec_module
    from orad.training import TrainConfig

    paper = spec_module.load("paper")
    presets = {}
    for job in paper.jobs:
        if job.seed != 0 or job.lam not in (0.0, 1.0):
            continue
        config = TrainConfig(dataset=job.dataset, algo=job.algo, steps=job.steps,
                             seeds=tuple(sorted({j.seed for j in paper.jobs})),
                             eval_every=paper.evaluation.curve_every, eval_episodes=paper.evaluation.curve_episodes,
                             defense=DefenseConfig(kind=job.defense, attack=job.training_attack, lam=job.lam or 1.0,
                                                   **job.conventions))
        algo = get_algorithm(job.algo)
        folder = job.algo if job.defense == "none" else f"{job.algo}-{job.defense}-defense"
        what = algo.title + ("" if job.defense == "none" else f" with the {job.defense} defense (lambda 1)")
        header = (f"# The paper's run: {what} on {job.dataset}, {job.steps:,} steps x 5 seeds (Sec. 5).\n"
                  f"#   orad train --config {folder}/{job.dataset} --out runs/{folder}-{job.dataset}\n"
                  "# Generated from the `paper` sweep preset by `python -m orad.config_file`; do not edit.\n")
        presets[f"{folder}/{job.dataset}.toml"] = dumps(resolved(config, algo.config_cls()), "toml", header)
    return presets


if __name__ == "__main__":
    import shutil

    shutil.rmtree(PRESETS, ignore_errors=True)
    for name, text in paper_presets().items():
        (PRESETS / name).parent.mkdir(parents=True, exist_ok=True)
        (PRESETS / name).write_text(text)
    print(f"wrote {len(paper_presets())} configs under {PRESETS}")
