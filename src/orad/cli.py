"""The `orad` command line: a thin layer that parses, calls the library and prints.

Results go to stdout (a table, or JSON with --json); logs and progress go to stderr. Bad input of any kind
(an option, a file, a run directory) ends with one `orad: error: ...` line and exit status 2, no traceback.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import typing
from pathlib import Path

from orad import __version__
from orad.errors import OradError
from orad.options import field_types

EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130

EPILOG_TRAIN = """\
examples:
  orad train --dataset hopper-standin --steps 10000 --seed 0 --out runs/demo
  orad train --dataset ~/d4rl/walker2d_medium_replay-v2.hdf5 --seeds 0,1,2,3,4 --out runs/wmr
  orad train --dataset mujoco/hopper/expert-v0 --steps 500000 --out runs/hopper-expert   # local Minari
  orad train --algo cql --dataset walker2d-medium-replay --out runs/cql-wmr
  orad train --algo td3bc --defense actor --lam 1 --dataset hopper-expert --out runs/td3bc-actor-def
  orad train --algo bcq --defense critic --defense-attack random --lam 0.5 --dataset hopper-expert --out runs/b

Running the same command again on an unfinished --out resumes from its last checkpoint (and says so);
on a finished one it reports the result without training again.
"""


def _comma_separated(kind: type, noun: str):
    """An argparse type for '1,2,3'-style lists of `kind`."""
    def parse(text: str) -> tuple:
        items = text.split(",")
        if text.strip() and any(not x.strip() for x in items):
            raise argparse.ArgumentTypeError(f"empty item in {text!r}; expected comma-separated {noun}s")
        try:
            values = tuple(kind(x) for x in items if x.strip())
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected comma-separated {noun}s, got {text!r}") from None
        if not values:
            raise argparse.ArgumentTypeError(f"expected at least one {noun}")
        return values

    return parse


_parse_int_tuple = _comma_separated(int, "integer")
_parse_floats = _comma_separated(float, "number")


def _converter(kind, default):
    """(argparse type, shown default) for a config field's type, or None for types the CLI does not set."""
    if typing.get_origin(kind) is tuple:
        return _parse_int_tuple, ",".join(str(v) for v in default)
    if kind in (int, float, str):
        return kind, default
    return None


# DefenseConfig field -> its `orad train` flag
DEFENSE_FLAGS = {"kind": "--defense", "lam": "--lam", **{name: "--defense-" + name.replace("_", "-") for name in (
    "attack", "eps", "steps", "step_size", "actor_target", "critic_reduce", "clean_target", "actor_divergence")}}


def _add_dataclass_options(parser: argparse.ArgumentParser, cls: type, skip: tuple[str, ...] = (),
                           flags: dict[str, str] | None = None, dest_prefix: str = "") -> None:
    """One --option per dataclass field, typed, with the field's help text and default. `flags` renames
    options (field -> flag); `dest_prefix` keeps fields of different configs apart in the namespace."""
    types = field_types(cls)
    for field in dataclasses.fields(cls):
        if field.name in skip:
            continue
        converted = _converter(types[field.name], field.default)
        if converted is None:
            continue
        converter, shown = converted
        flag = (flags or {}).get(field.name, "--" + field.name.replace("_", "-"))
        parser.add_argument(flag, dest=dest_prefix + field.name, type=converter, default=None,
                            metavar=field.name.upper(), help=f"{field.metadata.get('help', '')} (default: {shown})")


def _add_algorithm_options(parser: argparse.ArgumentParser) -> None:
    """The hyperparameters of every algorithm. Each field is `--ALGO-NAME` (e.g. --td3bc-alpha), accepted only
    with that --algo; the short `--NAME` sets the field of that name of whichever algorithm --algo chose, so two
    algorithms may own fields of the same name with different meanings (the help gives each one's)."""
    from orad.algos import ALGORITHMS

    seen: dict[str, list] = {}
    for algo in ALGORITHMS.values():
        types = field_types(algo.config_cls)
        for field in dataclasses.fields(algo.config_cls):
            converted = _converter(types[field.name], field.default)
            if converted is not None:
                seen.setdefault(field.name, []).append((algo, field, converted))
                flag = f"--{algo.name}-{field.name.replace('_', '-')}"
                parser.add_argument(flag, dest=f"algo.{algo.name}.{field.name}", type=converted[0], default=None,
                                    help=argparse.SUPPRESS)
    group = parser.add_argument_group(
        "algorithm hyperparameters", "each applies to the algorithms named; every one is also --ALGO-NAME "
        "(e.g. --td3bc-alpha, --cql-n-actions), accepted only with that --algo")
    for name, uses in seen.items():
        helps = {f.metadata.get("help", "") for _, f, _ in uses}
        shown = [(a.name, converted[1]) for a, _, converted in uses]
        if len(helps) == 1:
            names = "/".join(a for a, _ in shown)
            defaults = f"{names}; default {shown[0][1]}" if len({v for _, v in shown}) == 1 else \
                ", ".join(f"{a} {v}" for a, v in shown)
            text = f"{helps.pop()} ({defaults})"
        else:  # the same name means different things to different algorithms: say each
            text = "; ".join(f"{a.name}: {f.metadata.get('help', '')} (default {c[1]})" for a, f, c in uses)
        group.add_argument("--" + name.replace("_", "-"), dest="algo_" + name, type=uses[0][2][0], default=None,
                           metavar=name.upper(), help=text)


def _algorithm_config_from_args(algo, args: argparse.Namespace):
    """The chosen algorithm's config from the flags given; a flag of another algorithm is an error."""
    from orad.errors import ConfigError

    own = {f.name for f in dataclasses.fields(algo.config_cls)}
    given = {k[len("algo_"):]: v for k, v in vars(args).items() if k.startswith("algo_") and v is not None}
    foreign = sorted(set(given) - own)
    if foreign:
        raise ConfigError(f"{', '.join('--' + f.replace('_', '-') for f in foreign)} not an option of "
                          f"{algo.name} (--algo {algo.name}); see `orad train --help`")
    for key, value in vars(args).items():
        if not key.startswith("algo.") or value is None:
            continue
        _, owner, name = key.split(".", 2)
        flag = f"--{owner}-{name.replace('_', '-')}"
        if owner != algo.name:
            raise ConfigError(f"{flag} is an option of {owner}, not of {algo.name} (--algo {algo.name})")
        if name in given and given[name] != value:
            raise ConfigError(f"{flag} {value} and --{name.replace('_', '-')} {given[name]} disagree; give one")
        given[name] = value
    return algo.config_cls(**given)


def _config_from_args(cls: type, args: argparse.Namespace, dest_prefix: str = "", **overrides):
    values = {f.name: getattr(args, dest_prefix + f.name) for f in dataclasses.fields(cls)
              if getattr(args, dest_prefix + f.name, None) is not None}
    return cls(**{**values, **overrides})


def _print_json(obj) -> None:
    print(json.dumps(obj, indent=2, sort_keys=True))


def _log(args):
    quiet = getattr(args, "quiet", False)
    return (lambda _msg: None) if quiet else (lambda msg: print(msg, file=sys.stderr, flush=True))


# ---- data ---------------------------------------------------------------------------------------------

def cmd_data_info(args) -> int:
    from orad.data.registry import load_dataset
    from orad.scores import normalized_score

    dataset, spec = load_dataset(args.path, args.env, log=_log(args))
    info = {**dataset.summary(), "env": spec.name, "gym_id": spec.gym_id}
    if "ref_min_score" in dataset.metadata:  # a Minari dataset normalizes against its own references
        low, high = dataset.metadata["ref_min_score"], dataset.metadata["ref_max_score"]
        info["return_normalized_minari_refs"] = float(100 * (dataset.episode_returns.mean() - low) / (high - low))
        info["minari_ref_scores"] = f"{low:.6g} / {high:.6g} (ref_min_score / ref_max_score of its metadata)"
        return _print_info(info, args)
    info["return_normalized_d4rl"] = float(normalized_score(spec, dataset.episode_returns).mean())
    try:
        info["return_normalized_v5"] = float(normalized_score(spec, dataset.episode_returns, "v5").mean())
    except OradError:
        pass  # no v5 references for this environment in the zoo yet
    return _print_info(info, args)


def _print_info(info: dict, args) -> int:
    if args.json:
        _print_json(info)
    else:
        width = max(len(k) for k in info)
        for key, value in info.items():
            print(f"{key:<{width}}  {value:.4g}" if isinstance(value, float) else f"{key:<{width}}  {value}")
    return 0


def cmd_data_validate(args) -> int:
    from orad.data.validate import validate_dataset

    try:
        report = validate_dataset(args.path, args.env, log=_log(args))
    except OradError as err:
        if args.json:
            _print_json({"valid": False, "path": args.path, "error": str(err)})
            return EXIT_BAD_INPUT
        raise
    if args.json:
        _print_json(report)
    else:
        print(f"OK  {args.path}: {report['transitions']} transitions, {report['episodes']} episodes, {report['env']}")
        for check in report["checks"]:
            print(f"  ok    {check}")
        for warning in report["warnings"]:
            print(f"  warn  {warning}")
    return 0


def cmd_data_list(args) -> int:
    from orad.data.registry import cached_path, dataset_names, expected_size

    rows = []
    for name in dataset_names():
        path = cached_path(name)
        rows.append({"name": name, "transitions": expected_size(name), "built": path.is_file(), "path": str(path),
                     "size_mb": round(path.stat().st_size / 1e6, 2) if path.is_file() else None})
    if args.json:
        _print_json(rows)
    else:
        print(f"{'name':<28} {'transitions':>11} {'built':<6} {'file':>9}  path")
        for r in rows:
            size = f"{r['size_mb']:.1f} MB" if r["built"] else "-"
            count = f"{r['transitions']:,}" if r["transitions"] else "no zoo yet"
            print(f"{r['name']:<28} {count:>11} {'yes' if r['built'] else 'no':<6} {size:>9}  {r['path']}")
    return 0


def cmd_data_build(args) -> int:
    import time

    from orad.data import builder, minari
    from orad.data.registry import build_progress, cached_path, ensure_built
    from orad.zoo import sha256_of

    started = time.perf_counter()
    if args.out or args.transitions or args.seed:
        if args.name not in builder.NAMES:
            builder.parse_name(args.name)  # raises with the list of valid names
        path = Path(args.out or cached_path(f"{args.name}-n{args.transitions or 'full'}-s{args.seed}")).expanduser()
        with build_progress(args.name, not args.no_progress) as bar:
            builder.build(args.name, path, transitions=args.transitions, seed=args.seed, progress=bar)
    else:
        path = cached_path(args.name)
        if path.is_file() and args.force:
            path.unlink()
        path = ensure_built(args.name, log=_log(args), progress=not args.no_progress)
    seconds = time.perf_counter() - started
    from orad.data.d4rl import read

    dataset = read(path)
    info = {"name": args.name, "path": str(path), "sha256": sha256_of(path), "transitions": dataset.size,
            "episodes": int(len(dataset.episode_lengths)), "seconds": seconds}
    if args.minari:
        info["minari"] = str(minari.write(dataset, f"orad/{dataset.env}/{args.name.split('-', 1)[1]}-v0"))
    if args.json:
        _print_json(info)
    else:
        print(f"{args.name}: {info['transitions']} transitions, {info['episodes']} episodes -> {path}")
        print(f"  sha256 {info['sha256']}  ({seconds:.1f} s)")
        if args.minari:
            print(f"  Minari copy: {info['minari']}")
    return 0


# ---- zoo ----------------------------------------------------------------------------------------------

def cmd_zoo_train(args) -> int:
    from orad.data.online_sac import OnlineSACConfig, train_online_sac

    config = _config_from_args(OnlineSACConfig, args, env=args.env)
    out = train_online_sac(config, args.out, log=_log(args), warm_start=args.warm_start)
    print(f"online SAC run in {out}; export it into the zoo with `orad zoo export {out}`")
    return 0


def cmd_zoo_bundle(args) -> int:
    from orad.data.online_sac import export_bundle

    print(f"bundle written to {export_bundle(args.run_dir, args.out)}")
    return 0


def cmd_zoo_export(args) -> int:
    from orad.zoo.export import export_run

    entry = export_run(args.run_dir, episodes=args.episodes, log=_log(args))
    if args.json:
        _print_json(entry)
    return 0


def cmd_zoo_list(args) -> int:
    from orad.zoo import load_manifest

    envs = load_manifest().get("envs", {})
    rows = [{"env": env, "level": level, "step": p["step"], "return_mean": p["return_mean"],
             "return_std": p["return_std"], "episodes": p["episodes"]}
            for env, entry in envs.items() for level, p in entry["policies"].items()]
    if args.json:
        _print_json(rows)
    elif not rows:
        print("the zoo is empty")
    else:
        print(f"{'env':<12} {'level':<8} {'step':>9} {'return (stochastic, mean +- std)':>34}")
        for r in rows:
            print(f"{r['env']:<12} {r['level']:<8} {r['step']:>9} {r['return_mean']:>22.1f} +- {r['return_std']:<8.1f}"
                  f" ({r['episodes']} ep)")
    return 0


# ---- train / eval -------------------------------------------------------------------------------------

def _merge_config_file(args) -> str:
    """Fill the options not given on the command line from --config FILE; returns the file's format."""
    from orad import config_file
    from orad.errors import ConfigError

    if args.config is None:
        return "toml"
    options = config_file.train_options(args.config)
    if args.seed is not None or args.seeds is not None:  # --seed/--seeds on the command line replace the file's
        options.pop("seed", None), options.pop("seeds", None)
    algo = args.algo or options.get("algo", "td3bc")
    for dest, value in options.items():
        if dest.startswith("algo."):
            owner, name = dest.split(".")[1:]
            if owner != algo:
                raise ConfigError(f"--config {args.config}: [{owner}] holds {owner}'s hyperparameters, "
                                  f"but --algo {algo}")
            if getattr(args, "algo_" + name, None) is not None:  # the short flag given on the command line wins
                continue
        if getattr(args, dest, None) is None:
            setattr(args, dest, value)
    return config_file.file_format(args.config)


def cmd_train(args) -> int:
    from orad.algos import get_algorithm
    from orad.defenses import DefenseConfig
    from orad.errors import ConfigError
    from orad.training import TrainConfig, train

    config_format = _merge_config_file(args)
    if args.out is None:
        raise ConfigError("--out RUN_DIR is required (or `out = \"...\"` in the --config file)")
    tracking = _tracking_from_args(args)

    algo = get_algorithm(args.algo if args.algo is not None else "td3bc")
    algo_config = _algorithm_config_from_args(algo, args)
    defense = _config_from_args(DefenseConfig, args, dest_prefix="defense_")
    if defense.kind == "none":  # a defense setting without a defense would be silently ignored
        given = [f.name for f in dataclasses.fields(DefenseConfig)
                 if f.name != "kind" and getattr(args, "defense_" + f.name) is not None]
        if given:
            raise ConfigError(f"{', '.join(DEFENSE_FLAGS[n] for n in given)} only appl"
                              f"{'ies' if len(given) == 1 else 'y'} with --defense critic or --defense actor")
    seeds = args.seeds if args.seeds is not None else ((args.seed,) if args.seed is not None else None)
    overrides = {"algo_config": algo_config, "defense": defense, "algo": algo.name}
    if seeds is not None:
        overrides["seeds"] = seeds
    config = _config_from_args(TrainConfig, args, **overrides)
    from orad.algos.common import UPDATE_METRICS

    result = train(config, args.out, progress=not args.no_progress, log=_log(args), tracking=tracking,
                   config_format=config_format)
    summary = {"run_dir": str(result.run_dir), "algo": algo.name, "defense": dataclasses.asdict(defense),
               "steps": result.steps, "seeds": list(result.seeds), "wall_clock_s": result.wall_clock_s,
               "updates_per_s": result.updates_per_s, "resumed_from": result.resumed_from,
               "final_metrics": result.final_metrics}
    if args.json:
        _print_json(summary)
    else:
        title = algo.title + ("" if defense.kind == "none" else f" + {defense.kind} defense (lambda {defense.lam}, "
                              f"training attack {defense.training_attack})")
        print(f"run {result.run_dir}: {title}, {result.steps} steps x {len(result.seeds)} seed(s), "
              f"{result.wall_clock_s:.1f} s training, {result.updates_per_s:.0f} updates/s")
        for m in result.final_metrics:
            shown = [k for k in (*UPDATE_METRICS, *algo.shown_metrics) if k in m]
            print(f"  seed {m['seed']}: " + "  ".join(f"{k} {m[k]:.4g}" for k in shown))
    return 0


def cmd_sweep(args) -> int:
    from orad.experiments import spec as spec_module
    from orad.experiments.runner import run_sweep

    if args.status:
        return _sweep_status(args)
    if args.spec is None:
        from orad.errors import ConfigError

        raise ConfigError("give a spec file or preset name (or --status --store FILE to see a store's progress)")
    spec = spec_module.load(args.spec)
    if args.workers is not None and args.workers <= 0:
        from orad.errors import ConfigError

        raise ConfigError(f"--workers must be a positive integer (got {args.workers})")
    store = Path(args.store) if args.store else Path("runs") / "sweeps" / spec.name / "results.sqlite"
    tracking = _tracking_from_args(args, group=spec.name)
    counts = run_sweep(spec, store, workers=args.workers, log=_log(args), backend=args.backend, address=args.address,
                       vmap=args.vmap, tracking=tracking, first=tuple(args.first))
    if args.json:
        _print_json({"spec": spec.name, "store": str(store), **counts})
    else:
        print(f"sweep {spec.name}: {counts['done']} done, {counts['failed']} failed, {counts['pending']} pending; "
              f"store {store}")
    return 0 if counts["failed"] == 0 and counts["pending"] == 0 else 1


def _sweep_status(args) -> int:
    """`orad sweep --status`: a store's progress, read-only (safe beside the sweep that writes it)."""
    from orad.errors import ConfigError
    from orad.experiments import spec as spec_module
    from collections import Counter

    from orad.experiments.runner import run_progress
    from orad.experiments.store import Store, run_alive

    if args.store is None and args.spec is None:
        raise ConfigError("--status needs --store FILE (or the spec whose default store to read)")
    store_path = Path(args.store) if args.store else (
        Path("runs") / "sweeps" / spec_module.load(args.spec).name / "results.sqlite")
    if not store_path.is_file():
        raise ConfigError(f"{store_path}: no such results store")
    store = Store(store_path, read_only=True)
    try:
        with store.snapshot():  # one read transaction: runs and evaluations of the same moment
            counts, runs, stored = store.counts(), store.runs(), store.evals()
    finally:
        store.close()
    evals, per_run = len(stored), Counter(e["run_key"] for e in stored)
    running = [{"label": r["label"], "worker": r["worker"], "progress": run_progress(store_path, r, per_run[r["key"]])}
               for r in runs if r["status"] == "running"]
    failed = [r for r in runs if r["status"] == "failed"]
    # a finished run reopened because the spec asks for evaluations it lacks: trained, only evaluations to make
    again = sum(r["status"] in ("pending", "running") and r["finished"] is not None for r in runs)
    gone = sum(r["status"] == "running" and not run_alive(r) for r in runs)  # rows whose worker died
    summary = {"store": str(store_path), **counts, "runs": len(runs), "evals": evals, "to_evaluate_again": again,
               "running_worker_gone": gone, "running_runs": running,
               "failed_runs": [{"label": r["label"], "error": (r["error"] or "").splitlines()[-1:]} for r in failed]}
    if args.json:
        _print_json(summary)
    else:
        print(f"{store_path}: {counts['done']}/{len(runs)} runs done, {counts['running']} running"
              + (f" ({gone} of them with their worker gone, to be handed out again)" if gone else "")
              + f", {counts['pending']} pending, {counts['failed']} failed"
              + (f" ({again} of the runs not done are trained, with only evaluations left)" if again else "")
              + f"; {evals} evaluations stored")
        for r in running:
            print(f"  running: {r['label']} ({r['worker']}): {r['progress']}")
        for r in failed:
            print(f"  failed: {r['label']}: {(r['error'] or '').strip().splitlines()[-1:] or ''}")
    return 0


def cmd_report(args) -> int:
    from orad.errors import ConfigError
    from orad.report import REPORT_FILES, write_report

    if args.lam is not None and args.select is not None:
        raise ConfigError("--lambda fixes the lambda of every defense, --select chooses one per dataset: give one")
    select = "fixed" if args.lam is not None else args.select or "paper"
    out = write_report(args.store, args.out, select=select, reps=args.reps, lam=args.lam)
    written = sorted(name for name in REPORT_FILES if (out / name).is_file())
    print(f"report written to {out}: {', '.join(written)}")
    return 0


def cmd_eval(args) -> int:
    from orad import fileio
    from orad.evaluation import evaluate
    from orad.policy import load_policy

    tracking = _tracking_from_args(args)
    policy = load_policy(args.run_dir)
    result = evaluate(policy, episodes=args.episodes, env_seed=args.env_seed, reference=args.ref)
    summary = {**result.summary(), "run_dir": args.run_dir, "env_seed": args.env_seed}
    _log_evaluations(tracking, args.run_dir, [summary])
    fileio.write_json(Path(args.run_dir).expanduser() / f"eval_{args.episodes}ep_seed{args.env_seed}.json", summary)
    if args.json:
        _print_json(summary)
    else:
        print(f"{result.env}: {result.returns.shape[1]} episodes per seed (env seeds {args.env_seed}+i)")
        print(f"{'seed':>6} {'return':>10} {'normalized':>11} {'length':>8}")
        for row in summary["per_seed"]:
            print(f"{row['seed']:>6} {row['return_mean']:>10.1f} {row['normalized_mean']:>11.1f} {row['length_mean']:>8.0f}")
        print(f"{'all':>6} {summary['return_mean']:>10.1f} {summary['normalized_mean']:>11.1f}"
              f"   (normalized against {args.ref} references: 0 random, 100 expert)")
    return 0


def cmd_attack(args) -> int:
    from orad.attacks import AttackConfig, parse_attacks
    from orad.robustness import attack_report, format_report

    names = parse_attacks(args.attacks)
    for eps in args.eps:
        AttackConfig(eps=eps, steps=args.steps, step_size=args.step_size, threat_model=args.threat_model).validate()
    tracking = _tracking_from_args(args)
    if tracking.active and args.run_dir is None:
        raise OradError("--log records the scores in an orad run's trackers: it needs a RUN_DIR, not --policy")
    policy, work_dir, source = _attacked_policy(args)
    settings = {}
    for needs in _auxiliaries():  # each auxiliary model's settings from its --PREFIX-FIELD flags (Q_R: --rc-*)
        prefix = needs.flag_prefix + "_"
        settings[needs.name] = _config_from_args(needs.settings(), argparse.Namespace(**{
            k[len(prefix):]: v for k, v in vars(args).items() if k.startswith(prefix)}))
    report = attack_report(policy, work_dir, names, tuple(args.eps), steps=args.steps, step_size=args.step_size,
                           clip_to_data_range=not args.no_range_clip, threat_model=args.threat_model,
                           episodes=args.episodes, env_seed=args.env_seed, attack_seed=args.attack_seed,
                           reference=args.ref, auxiliary_settings=settings, log=_log(args), source=source)
    if tracking.active:
        _log_evaluations(tracking, args.run_dir, report["results"])
    if args.json:
        _print_json(report)
    else:
        print(format_report(report, policy))
    return 0


def _log_evaluations(tracking, run_dir: str, summaries: list[dict]) -> None:
    """Scores of a run's evaluations into its trackers, at the step the run trained to."""
    if not tracking.active:
        return
    from orad.rundir import RunDir
    from orad.tracking import log_evaluations

    run = RunDir.at(run_dir)
    log_evaluations(tracking, run.path, summaries, int(run.read_json(run.result_file)["steps"]),
                    run.read_json(run.run_file)["identity"])


def _attacked_policy(args):
    """(policy, folder for its Q_R cache and reports, what the report records as its source) of `orad attack`:
    a run directory, or a policy file from another library."""
    from orad.envs import get_env

    imported = {"--critic": args.critic, "--dataset": args.dataset, "--obs-stats": args.obs_stats,
                "--out": args.out, "--policy-input": args.policy_input}
    if (args.run_dir is None) == (args.policy is None):
        raise OradError("give a RUN_DIR (a policy orad trained) or --policy FILE.onnx (one from another library)")
    if args.run_dir is not None:
        given = [flag for flag, value in imported.items() if value is not None]
        if given:
            raise OradError(f"{', '.join(given)} apply to --policy FILE, not to a run directory")
        from orad.policy import load_policy

        policy = load_policy(args.run_dir)
        if args.env and get_env(args.env).name != policy.env.name:
            raise OradError(f"{args.run_dir} is a {policy.env.gym_id} run, not {get_env(args.env).gym_id}")
        return policy, Path(args.run_dir).expanduser(), {"run_dir": args.run_dir}
    if args.env is None:
        raise OradError("--policy needs --env ENV (hopper, halfcheetah or walker2d): the environment it acts in")
    from orad import external_policy

    spec = get_env(args.env)
    stats = external_policy.observation_stats(spec, args.dataset, args.obs_stats)
    policy = external_policy.from_onnx(args.policy, spec, stats, args.critic, args.policy_input or "raw")
    identity = external_policy.policy_identity(policy, stats)
    source = {"policy": str(args.policy), "critic": None if args.critic is None else str(args.critic),
              "policy_input": args.policy_input or "raw", "observation_stats": stats.source,
              "policy_identity": identity}
    out = args.out or Path("orad-attacks") / f"{Path(args.policy).stem}-{identity[:8]}"
    return policy, external_policy.claim_work_dir(out, identity, source), source


def _auxiliaries():
    from orad.attacks import AUXILIARIES

    return AUXILIARIES.values()


# ---- parser -------------------------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="orad",
        description="Offline RL Attacks & Defenses: train offline RL policies on D4RL-style MuJoCo datasets, "
        "attack them through their observations, train defended policies, and report the results with reliable "
        "statistics.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Run `orad COMMAND --help` for each command's options.",
    )
    parser.add_argument("--version", action="version", version=f"orad {__version__}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    _add_data_commands(commands)
    _add_zoo_commands(commands)
    _add_train_command(commands)
    _add_sweep_command(commands)
    _add_report_command(commands)
    _add_eval_command(commands)
    _add_attack_command(commands)
    _add_export_command(commands)
    return parser


def cmd_export(args) -> int:
    from orad.export import export

    summary = export(args.run_dir, args.format, out=args.out, critic=args.critic, seed=args.seed)
    if args.json:
        _print_json(summary)
        return 0
    for role, path in summary["files"].items():
        print(f"{role:>10}: {path}")
    if summary["format"] == "onnx":
        errors = ", ".join(f"{k} {v:.2g}" for k, v in summary["max_abs_error"].items())
        print(f"read back with orad's ONNX runtime on {summary['checked_rows']} observations: largest difference "
              f"from orad's own {errors}" + (" (Q: relative)" if "critic" in summary["max_abs_error"] else ""))
        if summary["frozen_latents"]:
            print("note: BCQ's latents are drawn once (from the seed) and shared by every state in the file")
        files = summary["files"]
        critic = f" --critic {files['critic']}" if "critic" in files else ""
        print(f"attack it again from the file:\n  orad attack --policy {files['policy']}{critic} --env "
              f"{summary['env']} --obs-stats {files['obs_stats']} --out RUN_DIR")
    return 0


def _add_export_command(commands) -> None:
    """`orad export`."""
    from orad.export import FORMATS

    export = commands.add_parser(
        "export", help="write a trained policy as ONNX (for any runtime) or as plain NumPy weights",
        description="Export the policy of a finished run. ONNX: a self-contained model per file (raw observations "
        "in, actions out, the data's normalisation inside; with --critic Q1 as a second file), checked against "
        "orad's own actions before it is kept, plus obs_stats.json for `orad attack --policy`. npz: every seed's "
        "weights and the observation statistics in a documented layout (see README, 'Exporting a policy').",
        epilog="examples:\n  orad export runs/demo --format onnx --critic\n  orad export runs/demo --format npz --out "
        "/tmp/demo-weights", formatter_class=argparse.RawDescriptionHelpFormatter)
    export.add_argument("run_dir", metavar="RUN_DIR", help="a finished run directory")
    export.add_argument("--format", default="onnx", choices=FORMATS, help="onnx or npz (default: onnx)")
    export.add_argument("--out", default=None, metavar="DIR", help="folder to write into (default: RUN_DIR/export)")
    export.add_argument("--critic", action="store_true", help="ONNX: also export the first critic, Q1(s, a)")
    export.add_argument("--seed", type=int, default=None, help="ONNX: which of the run's seeds (default: its first)")
    export.add_argument("--json", action="store_true", help="print what was written as JSON")
    export.set_defaults(func=cmd_export)


def _add_data_commands(commands) -> None:
    """`orad data info|validate|list|build`."""
    data = commands.add_parser("data", help="inspect, validate and list datasets",
                               description="Inspect, validate and list offline datasets.")
    data_commands = data.add_subparsers(dest="data_command", metavar="SUBCOMMAND", required=True)
    for name, func, text in (
        ("info", cmd_data_info, "summary of a dataset: sizes, episodes, returns, normalized score"),
        ("validate", cmd_data_validate, "check a dataset file for every problem orad can detect"),
    ):
        sub = data_commands.add_parser(name, help=text, description=text[0].upper() + text[1:] + ".",
                                       epilog="PATH is a dataset name (see `orad data list`), a D4RL-format .hdf5, "
                                       "a .npz with the same arrays, a Minari dataset folder or a Minari id.")
        sub.add_argument("path", metavar="PATH", help="dataset name or path")
        sub.add_argument("--env", default=None, help="environment the data is for (default: from the file)")
        sub.add_argument("--json", action="store_true", help="print machine-readable JSON")
        sub.set_defaults(func=func)
    sub = data_commands.add_parser("list", help="named datasets and whether they are built",
                                   description="Named datasets; each is built into $ORAD_HOME on first use.")
    sub.add_argument("--json", action="store_true", help="print machine-readable JSON")
    sub.set_defaults(func=cmd_data_list)
    sub = data_commands.add_parser(
        "build", help="build a D4RL-protocol dataset from the behaviour-policy zoo",
        description="Build a named dataset (see `orad data list`) as a D4RL-format HDF5 file: stochastic rollouts of "
        "the committed SAC behaviour policies in gymnasium v5, 1000-step episodes, deterministic from --seed. "
        "By default into $ORAD_HOME/datasets (where train and eval find it); --out, --transitions or --seed "
        "build a variant elsewhere.",
        epilog="examples:\n  orad data build hopper-medium-replay\n  orad data build walker2d-expert --minari\n"
        "  orad data build hopper-random --transitions 5000 --seed 3 --out /tmp/tiny.hdf5",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    sub.add_argument("name", metavar="NAME", help="ENV-LEVEL, e.g. hopper-medium-replay")
    sub.add_argument("--seed", type=int, default=0, help="seed of the rollouts (default: 0)")
    sub.add_argument("--transitions", type=int, default=None, help="build only this many transitions")
    sub.add_argument("--out", default=None, help="write here instead of the cache")
    sub.add_argument("--force", action="store_true", help="rebuild even if the cached file exists")
    sub.add_argument("--minari", action="store_true", help="also export a Minari dataset under $MINARI_DATASETS_PATH")
    sub.add_argument("--no-progress", action="store_true", help="no progress bar")
    sub.add_argument("--json", action="store_true", help="print machine-readable JSON")
    sub.set_defaults(func=cmd_data_build)


def _add_zoo_commands(commands) -> None:
    """`orad zoo list|train|bundle|export`."""
    zoo_parser = commands.add_parser("zoo", help="the behaviour-policy zoo: list, train, export",
                                     description="Behaviour policies (SAC) the datasets are rolled out from.")
    zoo_commands = zoo_parser.add_subparsers(dest="zoo_command", metavar="SUBCOMMAND", required=True)
    sub = zoo_commands.add_parser("list", help="the committed policies and their returns")
    sub.add_argument("--json", action="store_true", help="print machine-readable JSON")
    sub.set_defaults(func=cmd_zoo_list)
    sub = zoo_commands.add_parser(
        "train", help="train a behaviour policy from scratch with online SAC (hours; resumable)",
        description="Online SAC on a gymnasium v5 environment with snapshots along the way (the long job behind "
        "the zoo: about 1.5-2 h per 1M steps on 2 CPU cores). Re-running the same command resumes a killed run.")
    sub.add_argument("env", metavar="ENV", help="hopper, halfcheetah or walker2d")
    sub.add_argument("--out", required=True, metavar="RUN_DIR", help="run directory (reused to resume)")
    from orad.data.online_sac import OnlineSACConfig

    _add_dataclass_options(sub, OnlineSACConfig, skip=("env", "sac"))
    sub.add_argument("--warm-start", default=None, metavar="BUNDLE",
                     help="continue a run from a bundle of `orad zoo bundle` (networks only; the buffer is refilled)")
    sub.add_argument("--quiet", action="store_true", help="no log lines on stderr")
    sub.set_defaults(func=cmd_zoo_train)
    sub = zoo_commands.add_parser(
        "bundle", help="save a small warm-start bundle of an online SAC run (to commit and continue later)",
        description="Write the networks and counters of a run's last checkpoint, its logs and its snapshots every "
        "20k steps into a small folder (no replay buffer, no optimizer moments) that a later session continues "
        "with `orad zoo train ENV --warm-start BUNDLE`.")
    sub.add_argument("run_dir", metavar="RUN_DIR")
    sub.add_argument("--out", required=True, metavar="BUNDLE")
    sub.set_defaults(func=cmd_zoo_bundle)
    sub = zoo_commands.add_parser(
        "export", help="turn an online SAC run into zoo entries (expert, medium, random, replay path)",
        description="Score the run's snapshots, choose expert / medium / random and the medium-replay path, and "
        "write them with their sha256 into the zoo manifest ($ORAD_ZOO, default: the package's zoo folder).")
    sub.add_argument("run_dir", metavar="RUN_DIR")
    sub.add_argument("--episodes", type=int, default=100, help="stochastic episodes per scored policy (default 100)")
    sub.add_argument("--json", action="store_true", help="print the manifest entry as JSON")
    sub.add_argument("--quiet", action="store_true", help="no log lines on stderr")
    sub.set_defaults(func=cmd_zoo_export)


def _add_tracking_options(parser) -> None:
    from orad.tracking import KINDS

    parser.add_argument("--log", default=None, metavar="TRACKERS",
                        help=f"also send metrics and scores to these trackers, comma-separated: {', '.join(KINDS)} "
                        "(TensorBoard and CSV files in the run directory, W&B runs: WANDB_MODE=offline needs no "
                        "account); none by default")
    parser.add_argument("--wandb-project", default=None, metavar="NAME", help="W&B project (default: orad)")


def _tracking_from_args(args, group: str = ""):
    from orad.tracking import TrackingConfig, parse_kinds

    kinds = args.log if isinstance(args.log, tuple) else parse_kinds(args.log or "")
    return TrackingConfig(kinds=kinds, project=args.wandb_project or "orad", group=group).validate()


def _add_train_command(commands) -> None:
    """`orad train`: the run, its defense and every algorithm's hyperparameters."""
    from orad.defenses import DefenseConfig
    from orad.training import TrainConfig

    train = commands.add_parser(
        "train", help="train an offline RL policy (resumes an unfinished run)",
        description="Train an offline RL algorithm on a dataset. Gradient steps run in compiled chunks; "
        "several seeds train side by side as one vmapped program.",
        epilog=EPILOG_TRAIN, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    train.add_argument("--out", default=None, metavar="RUN_DIR",
                       help="run directory (created; reused to resume); required unless the --config file has `out`")
    train.add_argument("--config", default=None, metavar="FILE",
                       help="a TOML or YAML file of these options (keys: the long options, '_' for '-'; sections "
                       "[defense] and [ALGO]); flags given here override it. A run's own RUN/config.toml works too")
    _add_tracking_options(train)
    _add_dataclass_options(train, TrainConfig, skip=("seeds", "algo_config", "defense"))
    train.add_argument("--seed", type=int, default=None, help="a single seed (default: 0)")
    train.add_argument("--seeds", type=_parse_int_tuple, default=None, metavar="S1,S2,...",
                       help="several seeds in one run, e.g. 0,1,2,3,4")
    defense_options = train.add_argument_group(
        "defense (a regularizer on J(Q) or J(pi) fed by a training attack on the replay samples)")
    _add_dataclass_options(defense_options, DefenseConfig, dest_prefix="defense_", flags=DEFENSE_FLAGS)
    _add_algorithm_options(train)
    train.add_argument("--json", action="store_true", help="print the result as JSON")
    train.add_argument("--no-progress", action="store_true", help="no progress bar")
    train.add_argument("--quiet", action="store_true", help="no log lines on stderr")
    train.set_defaults(func=cmd_train)


def _add_sweep_command(commands) -> None:
    """`orad sweep`."""
    sweep = commands.add_parser(
        "sweep", help="run a grid of training runs and evaluations into a results store (resumable)",
        description="Expand an experiment spec (a TOML file, or a preset: paper, paper-cpu, quick, smoke) into its "
        "training runs, train and evaluate each with one pinned worker process per core, and record everything in a "
        "SQLite results store. Killing the sweep loses at most the runs in flight; the same command again "
        "resumes and skips finished runs.",
        epilog="examples:\n  orad sweep smoke\n  orad sweep my_grid.toml --store runs/grid/results.sqlite --workers 2\n"
        "  orad sweep paper --workers 1 --vmap 25      # on one GPU: seeds x lambdas as 25-wide programs\n"
        "  orad sweep paper-cpu --first 'td3bc*/walker2d-*'   # the TD3+BC walker2d runs (Table 1's) first",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sweep.add_argument("spec", nargs="?", default=None,
                       help="a spec file (.toml) or a preset name (paper, paper-cpu, quick, smoke)")
    sweep.add_argument("--status", action="store_true",
                       help="only print the store's progress (runs done / running / pending / failed, evaluations, "
                       "and where each running job stands: training step, Q_R fit chunk or evaluations), "
                       "read-only: safe while a sweep writes it")
    sweep.add_argument("--store", default=None, help="results store (default: runs/sweeps/NAME/results.sqlite); "
                       "run directories go into runs/ beside it")
    sweep.add_argument("--workers", type=int, default=None, help="worker processes, one per core (default: all cores)")
    sweep.add_argument("--backend", default="local", choices=("local", "ray"),
                       help="local: pinned worker processes; ray: one-CPU Ray tasks (default: local)")
    sweep.add_argument("--address", default=None, help="Ray cluster address (default: a private local instance "
                       "bound to 127.0.0.1); the store must be on a filesystem all nodes see")
    sweep.add_argument("--vmap", type=int, default=1, metavar="N",
                       help="train up to N runs that differ only in seed and lambda as one vmapped program, then "
                       "evaluate each (the GPU path: a wide program fills the device; on a CPU it is not faster). "
                       "Numbers equal separate runs' up to float rounding (default: 1, every run alone)")
    sweep.add_argument("--first", action="append", default=[], metavar="PATTERN",
                       help="run the runs whose labels match PATTERN (fnmatch; labels look like "
                       "td3bc+actor(actor,1)/walker2d-expert/seed0) before all others; repeatable. Changes the "
                       "order only, never a number (default: the spec's order)")
    _add_tracking_options(sweep)
    sweep.add_argument("--json", action="store_true", help="print the final counts as JSON")
    sweep.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    sweep.set_defaults(func=cmd_sweep)


def _add_report_command(commands) -> None:
    """`orad report`."""
    report = commands.add_parser(
        "report", help="tables and figures of a results store (Markdown, LaTeX, PNG)",
        description="Aggregate a sweep's results store into the paper's tables and figures, from the store alone:\n"
        "  table1.md/.tex      IQM [95% stratified-bootstrap CI] per method under clean and each attack, % change\n"
        "                      (over the datasets every method has, at eps 0.05 when present; a method with\n"
        "                      runs still to finish is left out and named)\n"
        "  aggregate.md/.png   IQM, mean, median with CIs per dataset type and overall\n"
        "  per_task.md         mean +- std per dataset and method, with the selected lambda\n"
        "  lambda.md           every lambda of a method and dataset trained at several, beside the reported one\n"
        "  robustness.png      IQM against eps for each attack\n"
        "  profiles.png        performance profiles, clean and attacked\n"
        "  improvement.md      P(defended > undefended), clean and attacked; per dataset and attack over seeds\n"
        "  algorithms.md       each undefended algorithm against TD3+BC: clean, attacked, the drop, per attack\n"
        "  training_cost.md/.png   hours per 500k steps and updates/s per method\n"
        "  learning_curves.png clean score against step (specs with curve_every)\n"
        "  paper_comparison.md the paper's per-dataset rows and Table 1 against orad's CIs, cell by cell\n"
        "  claims.md           each claim of the paper about TD3+BC: reproduced / not reproduced / inconclusive\n"
        "  summary.json        every number\n\n"
        "example: orad report runs/sweeps/quick/results.sqlite --out docs/results/quick",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    report.add_argument("store", help="a results store (results.sqlite of `orad sweep`)")
    report.add_argument("--out", required=True, help="folder for the report")
    report.add_argument("--select", default=None, choices=("paper", "first-seed"),
                        help="lambda selection per method and dataset: paper (best under attack, optimistic; the "
                        "default) or first-seed (chosen on seed 0, reported on the other seeds)")
    report.add_argument("--lambda", dest="lam", type=float, default=None, metavar="L",
                        help="report every defense at lambda L instead of selecting (a preset's single weight, "
                        "with a sensitivity panel beside it: e.g. --lambda 1 for paper-cpu); the other lambdas are "
                        "in lambda.md")
    report.add_argument("--reps", type=int, default=2_000,
                        help="bootstrap resamples per interval (default 2000; rliable's papers use 50000, which "
                        "takes ~25x longer)")
    report.set_defaults(func=cmd_report)


def _add_eval_command(commands) -> None:
    """`orad eval`."""
    evaluation = commands.add_parser(
        "eval", help="evaluate a trained run in its environment",
        description="Run N episodes per seed of a trained run in parallel gymnasium v5 environments and report raw "
        "returns and D4RL-normalized scores. Episode i starts from environment seed ENV_SEED + i, so results are "
        "reproducible. The summary is also saved in RUN_DIR.",
    )
    evaluation.add_argument("run_dir", metavar="RUN_DIR", help="a finished run directory")
    evaluation.add_argument("--episodes", type=int, default=10, help="episodes per seed (default: 10)")
    evaluation.add_argument("--env-seed", type=int, default=12345, help="seed of the first episode (default: 12345)")
    evaluation.add_argument("--ref", choices=("d4rl", "v5"), default="d4rl",
                            help="score reference: D4RL's constants (default, comparable with the paper) or the "
                            "zoo's own gymnasium v5 random/expert returns")
    _add_tracking_options(evaluation)
    evaluation.add_argument("--json", action="store_true", help="print machine-readable JSON")
    evaluation.set_defaults(func=cmd_eval)


def _add_attack_command(commands) -> None:
    """`orad attack`: the attacks, the eps-ball and each auxiliary model's settings."""
    from orad.attacks import ATTACKS, AUXILIARIES, REGISTRY
    from orad.attacks.threat import THREAT_MODELS

    attack = commands.add_parser(
        "attack", help="evaluate a trained policy (an orad run or an ONNX file) under observation attacks",
        description="Evaluate a policy clean and under observation attacks applied at every step: "
        + "; ".join(f"{a.name}: {a.summary}" for a in REGISTRY.values()) + ". The eps-ball is in normalized "
        "observation units (raw radius eps * std) unless --threat-model says otherwise. Several --eps values give "
        "a robustness curve. The policy is an orad run directory, or --policy FILE.onnx from another library "
        "(d3rlpy: algo.save_policy('policy.onnx'); torch: torch.onnx.export) with the observation statistics "
        "that define the ball from --dataset or --obs-stats; a policy alone gets random, actor, robust critic and "
        "the sampling attacks, --critic FILE.onnx adds the attacks on its Q.",
        epilog="examples:\n  orad attack runs/hop --attacks clean,random,critic,actor --eps 0.05 --episodes 10\n"
        "  orad attack runs/hop --attacks all --eps 0,0.05,0.1,0.2 --json > curve.json\n"
        "  orad attack --policy d3rlpy_td3bc.onnx --env hopper --dataset hopper-medium-replay \\\n"
        "      --attacks clean,random,actor,robust_critic --eps 0.05,0.1\n"
        "  orad attack runs/hop --threat-model gaussian_raw --attacks clean,random --eps 0.05,0.1,0.15",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    attack.add_argument("run_dir", metavar="RUN_DIR", nargs="?", help="a finished run directory (or give --policy)")
    attack.add_argument("--attacks", default="clean,random,critic,robust_critic,actor",
                        help=f"comma-separated: clean, {', '.join(ATTACKS)}, or 'all'")
    attack.add_argument("--eps", type=_parse_floats, default=(0.05,), help="ball radius, or a list (default: 0.05)")
    attack.add_argument("--threat-model", choices=tuple(THREAT_MODELS), default="linf",
                        help="; ".join(f"{k}: {v}" for k, v in THREAT_MODELS.items()) + " (default: linf)")
    attack.add_argument("--steps", type=int, default=5, help="PGD steps (default: 5)")
    attack.add_argument("--step-size", type=float, default=0.01, help="PGD step size (default: 0.01)")
    attack.add_argument("--no-range-clip", action="store_true", help="do not clip s~ to the data's observation range")
    attack.add_argument("--episodes", type=int, default=10, help="episodes per seed (default: 10)")
    attack.add_argument("--env-seed", type=int, default=12345, help="seed of the first episode (default: 12345)")
    attack.add_argument("--attack-seed", type=int, default=0, help="seed of the attacks' randomness (default: 0)")
    attack.add_argument("--env", default=None, help="the environment: required with --policy; with RUN_DIR, refuse "
                        "the run unless it is for this environment")
    attack.add_argument("--ref", choices=("d4rl", "v5"), default="d4rl", help="score reference (default: d4rl)")
    imported = attack.add_argument_group("a policy from another library")
    imported.add_argument("--policy", metavar="FILE.onnx", default=None,
                          help="an ONNX policy: observations in, actions out (PyTorch pickles are refused)")
    imported.add_argument("--critic", metavar="FILE.onnx", default=None,
                          help="its critic Q(s, a): inputs (observation, action) or their concatenation")
    imported.add_argument("--dataset", metavar="NAME_OR_PATH", default=None,
                          help="the dataset whose observation mean/std define the ball (and min/max the range clip)")
    imported.add_argument("--obs-stats", metavar="FILE.json", default=None,
                          help='instead of --dataset: {"mean": [...], "std": [...]} (optional "min", "max")')
    imported.add_argument("--policy-input", choices=("raw", "normalized"), default=None,
                          help="what the model takes: raw observations (d3rlpy's export; default) or observations "
                          "normalized with those statistics (a CORL actor)")
    imported.add_argument("--out", metavar="DIR", default=None,
                          help="folder for its Q_R cache and reports (default: orad-attacks/STEM-IDENTITY)")
    for needs in AUXILIARIES.values():  # the settings of each auxiliary model an attack fits (Q_R: --rc-*)
        settings = needs.settings()
        group = attack.add_argument_group(f"{needs.name} model options")
        for field in dataclasses.fields(settings):
            kind = field_types(settings)[field.name]
            if kind in (int, float, str):
                group.add_argument(f"--{needs.flag_prefix}-{field.name.replace('_', '-')}",
                                   dest=f"{needs.flag_prefix}_{field.name}", type=kind, default=None,
                                   help=f"{field.metadata['help']} (default: {field.default})")
    _add_tracking_options(attack)
    attack.add_argument("--json", action="store_true", help="print machine-readable JSON")
    attack.add_argument("--quiet", action="store_true", help="no log lines on stderr")
    attack.set_defaults(func=cmd_attack)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "train" and args.seed is not None and args.seeds is not None:
        parser.error("give --seed or --seeds, not both")
    try:
        return args.func(args)
    except OradError as err:
        print(f"orad: error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("\norad: interrupted; run the same command again to resume", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
