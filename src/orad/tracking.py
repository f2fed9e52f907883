"""Live tracking in the tools people watch while training: TensorBoard, Weights & Biases, CSV files.

    orad train ... --log tensorboard,csv         orad eval RUN --log tensorboard      orad sweep SPEC --log wandb

Trackers are fed the records orad itself keeps (each metrics.jsonl line, each evaluation's score), so what a
tracker shows is what the run directory and the store hold. One stream per seed of a run:

    RUN/tensorboard/seed_<S>/events.out.tfevents.*   `tensorboard --logdir RUN/tensorboard`: one curve per seed
    RUN/csv/seed_<S>/<tag>.csv                       lines "epoch,step,value" (d3rlpy's CSV layout; epoch = the
                                                     line's number in its file), e.g. csv/seed_0/train/q_mean.csv
    RUN/wandb/                                       one W&B run per seed, id <run hash>-s<S>, project `orad`
                                                     (or --wandb-project), group: the sweep's spec or the run's name

Tags: `train/<metric>` (critic_loss, q_mean, actor_loss, defense_penalty, the algorithm's own, steps_per_s),
`curve/return` and `curve/normalized` (the learning curve's clean evaluations), and for each evaluation
`eval/<attack>[@eps]/normalized` and `.../return` at the run's final step.

A resumed run restarts at its checkpoint: TensorBoard purges the events after it and the CSV files drop their
lines after it, so no step appears twice. W&B cannot forget logged values; its x axis is orad's step
(`define_metric`), so values re-logged after a resume land on the same steps.
"""

from __future__ import annotations

import csv
import hashlib
import importlib
import json
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from orad import fileio
from orad.errors import ConfigError
from orad.options import option

KINDS = ("tensorboard", "wandb", "csv")
EXTRAS = {"tensorboard": ("tensorboardX", "tensorboard"), "wandb": ("wandb", "wandb")}  # module, pip extra
_NOT_SCALARS = {"step", "seed", "member", "lam", "wall_clock_s"}


@dataclass(frozen=True)
class TrackingConfig:
    """Where training and evaluation records are also sent (never part of a run's identity)."""

    kinds: tuple[str, ...] = option((), f"trackers, any of {', '.join(KINDS)} (none by default)")
    project: str = option("orad", "W&B project")
    group: str = option("", "W&B group (sweeps: the spec's name; empty: the run directory's name)")

    def validate(self) -> TrackingConfig:
        unknown = [k for k in self.kinds if k not in KINDS]
        if unknown:
            raise ConfigError(f"--log: unknown tracker {unknown[0]!r}; choose from {', '.join(KINDS)}")
        if len(set(self.kinds)) != len(self.kinds):
            raise ConfigError(f"--log: {','.join(self.kinds)} names a tracker twice")
        for kind in self.kinds:
            module, extra = EXTRAS.get(kind, (None, None))
            if module is not None:
                try:
                    importlib.import_module(module)
                except ImportError:
                    raise ConfigError(f"--log {kind} needs the {module} package: pip install 'orad[{extra}]'") from None
        return self

    @property
    def active(self) -> bool:
        return bool(self.kinds)


def parse_kinds(text: str) -> tuple[str, ...]:
    """'tensorboard,csv' -> ('tensorboard', 'csv'); '' or 'none' -> ()."""
    if text.strip().lower() in ("", "none"):
        return ()
    return tuple(k.strip() for k in text.split(",") if k.strip())


def training_scalars(row: dict) -> dict[str, float]:
    """The tags of one metrics.jsonl line."""
    scalars = {}
    for key, value in row.items():
        if key in _NOT_SCALARS or not isinstance(value, (int, float)) or isinstance(value, bool):
            continue
        if key.startswith("eval_"):  # the learning curve's clean evaluation at this step
            scalars["curve/" + key[len("eval_"):]] = float(value)
        else:
            scalars["train/" + key] = float(value)
    return scalars


def evaluation_scalars(attack: str, eps: float, normalized: float, episode_return: float) -> dict[str, float]:
    name = attack if attack == "clean" else f"{attack}@{eps:g}"
    return {f"eval/{name}/normalized": float(normalized), f"eval/{name}/return": float(episode_return)}


class Trackers:
    """The open trackers of one run directory, one stream per seed."""

    def __init__(self, config: TrackingConfig, run_dir: Path, seeds: Iterable[int], start_step: int | None,
                 identity: dict | None = None):
        self.seeds = tuple(seeds)
        self._sinks = []
        run_dir = Path(run_dir)
        for kind in config.kinds:
            if kind == "tensorboard":
                self._sinks.append(_TensorBoard(run_dir / "tensorboard", self.seeds, start_step))
            elif kind == "csv":
                self._sinks.append(_Csv(run_dir / "csv", self.seeds, start_step))
            elif kind == "wandb":
                self._sinks.append(_Wandb(run_dir, self.seeds, config, identity or {}))

    def log(self, seed: int, step: int, scalars: dict[str, float]) -> None:
        for sink in self._sinks:
            sink.log(seed, step, scalars)

    def log_rows(self, rows: list[dict]) -> None:
        """metrics.jsonl lines (each with its step and seed), on disk when this returns: a killed run's
        trackers hold what its metrics.jsonl holds."""
        for row in rows:
            self.log(int(row["seed"]), int(row["step"]), training_scalars(row))
        for sink in self._sinks:
            sink.flush()

    def close(self) -> None:
        for sink in self._sinks:
            sink.close()


def open_trackers(config: TrackingConfig | None, run_dir: str | os.PathLike, seeds, start_step: int | None = None,
                  identity: dict | None = None) -> Trackers | None:
    """Trackers for `run_dir`, or None when `config` names none. `start_step`: where (re)started training
    continues (records after it are dropped where the tracker can); None for records added after training."""
    if config is None or not config.active:
        return None
    return Trackers(config.validate(), Path(run_dir), seeds, start_step, identity)


def log_evaluations(config: TrackingConfig | None, run_dir: str | os.PathLike, summaries: list[dict], step: int,
                    identity: dict | None = None) -> None:
    """Evaluations of a run's policy (EvalResult.summary() dicts), per seed, at the run's trained `step`."""
    if not summaries:
        return
    trackers = open_trackers(config, run_dir, [r["seed"] for r in summaries[0]["per_seed"]], None, identity)
    if trackers is None:
        return
    try:
        for summary in summaries:
            for row in summary["per_seed"]:
                trackers.log(int(row["seed"]), step, evaluation_scalars(
                    summary["attack"], summary["eps"], row["normalized_mean"], row["return_mean"]))
    finally:
        trackers.close()


# ---- the three trackers ---------------------------------------------------------------------------------

class _TensorBoard:
    def __init__(self, root: Path, seeds, start_step: int | None):
        from tensorboardX import SummaryWriter

        # purge_step T drops the events at steps >= T left by a killed process; the checkpoint's own step stays.
        purge = None if not start_step else start_step + 1
        self.writers = {s: SummaryWriter(str(root / f"seed_{s}"), purge_step=purge) for s in seeds}

    def log(self, seed, step, scalars):
        writer = self.writers[seed]
        for tag, value in scalars.items():
            writer.add_scalar(tag, value, step)

    def flush(self):
        for writer in self.writers.values():
            writer.flush()

    def close(self):
        for writer in self.writers.values():
            writer.close()


class _Csv:
    def __init__(self, root: Path, seeds, start_step: int | None):
        self.dirs = {s: root / f"seed_{s}" for s in seeds}
        self.lines: dict[Path, int] = {}
        if start_step is not None:
            for folder in self.dirs.values():
                for path in folder.rglob("*.csv") if folder.is_dir() else ():
                    self._keep_until(path, start_step)

    @staticmethod
    def _keep_until(path: Path, step: int) -> None:
        rows = [r for r in csv.reader(path.read_text().splitlines())
                if len(r) == 3 and r[1].isdigit() and int(r[1]) <= step]  # (a line cut short is dropped)
        fileio.write_bytes(path, "".join(f"{i + 1},{r[1]},{r[2]}\n" for i, r in enumerate(rows)).encode())

    def log(self, seed, step, scalars):
        for tag, value in scalars.items():
            path = self.dirs[seed] / f"{tag}.csv"
            if path not in self.lines:
                path.parent.mkdir(parents=True, exist_ok=True)
                self.lines[path] = len(path.read_text().splitlines()) if path.exists() else 0
            self.lines[path] += 1
            fileio.append_text(path, f"{self.lines[path]},{step},{value!r}\n")

    def flush(self):
        pass  # each line is written and closed as it is logged

    def close(self):
        pass


class _Wandb:
    def __init__(self, run_dir: Path, seeds, config: TrackingConfig, identity: dict):
        import wandb

        digest = hashlib.sha256(json.dumps(identity, sort_keys=True, default=str).encode()).hexdigest()[:12]
        (run_dir / "wandb").mkdir(parents=True, exist_ok=True)
        self.runs = {}
        # A resumed run continues its W&B run online; offline, W&B cannot resume and starts another with the id.
        resume = None if os.environ.get("WANDB_MODE") in ("offline", "disabled") else "allow"
        for seed in seeds:
            try:
                run = wandb.init(project=config.project, group=config.group or run_dir.name,
                                 name=f"{run_dir.name}/seed_{seed}", id=f"{digest}-s{seed}", resume=resume,
                                 dir=str(run_dir), config={**identity, "seed": seed}, reinit="create_new",
                                 settings=wandb.Settings(silent=True, console="off"))
            except Exception as err:  # no account configured (UsageError), a bad WANDB_* setting (pydantic), ...
                self.close()
                first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
                raise ConfigError(f"--log wandb: cannot start a W&B run: {first} (set WANDB_MODE=offline to log "
                                  "without an account or network, and `wandb sync` later)") from None
            run.define_metric("step")
            run.define_metric("*", step_metric="step")
            self.runs[seed] = run

    def log(self, seed, step, scalars):
        self.runs[seed].log({**scalars, "step": step})

    def flush(self):
        pass  # W&B's own service process receives each record as it is logged

    def close(self):
        for run in self.runs.values():
            run.finish()
