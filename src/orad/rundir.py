"""The layout of a run directory, and what makes re-running a command resume instead of start over.

    RUN_DIR/run.json          what the run is: configs, task, dataset fingerprint, normalization (written first)
    RUN_DIR/checkpoint.msgpack  full training state of all seeds, with its step (atomic, checksummed, every N steps)
    RUN_DIR/checkpoint.prev.msgpack  the one before it (a damaged last checkpoint falls back to it)
    RUN_DIR/metrics.jsonl     one line per seed and logging interval
    RUN_DIR/policy.msgpack    the trained actors and normalization: what `load_policy` reads
    RUN_DIR/result.json       written last; its presence means the run finished
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

from orad import fileio
from orad.errors import RunDirError


@dataclass(frozen=True)
class RunDir:
    path: Path

    @classmethod
    def at(cls, path: str | os.PathLike) -> RunDir:
        return cls(Path(path).expanduser())

    @property
    def run_file(self) -> Path:
        return self.path / "run.json"

    @property
    def checkpoint_file(self) -> Path:
        return self.path / "checkpoint.msgpack"

    @property
    def previous_checkpoint_file(self) -> Path:
        """The checkpoint before the last one: kept so a damaged last checkpoint costs one interval, not the run."""
        return self.path / "checkpoint.prev.msgpack"

    @property
    def metrics_file(self) -> Path:
        return self.path / "metrics.jsonl"

    @property
    def policy_file(self) -> Path:
        return self.path / "policy.msgpack"

    @property
    def result_file(self) -> Path:
        return self.path / "result.json"

    @property
    def finished(self) -> bool:
        return self.result_file.is_file()

    def read_json(self, path: Path) -> dict:
        try:
            return json.loads(path.read_text())
        except FileNotFoundError:
            raise RunDirError(f"{self.path}: not a finished orad run (no {path.name})") from None
        except (OSError, ValueError) as err:
            raise RunDirError(f"{path}: unreadable ({err})") from None

    def claim(self, identity: dict, upgrade=lambda stored: stored) -> bool:
        """Start or re-enter a run: True if it already has state (resume), False if new.

        A directory that holds a different run (other configs or data) is refused rather than overwritten.
        `upgrade` reads an identity written by an earlier version as today's code names the same run.
        """
        if self.path.exists() and not self.path.is_dir():
            raise RunDirError(f"{self.path}: exists and is not a directory")
        if self.run_file.is_file():
            stored = self.read_json(self.run_file)
            stored["identity"] = upgrade(stored.get("identity", {}))
            if stored.get("identity") != identity:
                diffs = _differences(stored.get("identity", {}), identity)
                raise RunDirError(
                    f"{self.path} holds a different run ({'; '.join(diffs[:3])}); choose another --out "
                    "or delete the directory"
                )
            return True
        # A writer killed while writing run.json leaves only its temporary file: still a new run, not a stranger.
        fileio.remove_orphans(self.run_file)
        if self.path.is_dir() and any(self.path.iterdir()):
            raise RunDirError(f"{self.path}: not empty and not an orad run; choose another --out")
        try:
            self.path.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise RunDirError(f"cannot create run directory {self.path}: {err.strerror}") from None
        fileio.write_json(self.run_file, {"identity": identity})
        return False

    def append_metrics(self, rows: list[dict]) -> None:
        fileio.append_text(self.metrics_file, "".join(json.dumps(row) + "\n" for row in rows))

    def read_metrics(self) -> list[dict]:
        """Every complete metrics line (a line cut short by a kill is skipped)."""
        if not self.metrics_file.is_file():
            return []
        rows = []
        for line in self.metrics_file.read_text().splitlines():
            try:
                rows.append(json.loads(line))
            except ValueError:
                continue
        return rows

    def truncate_metrics(self, step: int) -> None:
        """Keep only metrics up to `step` (the checkpoint a resumed run restarts from), so none repeat."""
        fileio.truncate_jsonl(self.metrics_file, step)


def _differences(old: dict, new: dict, prefix: str = "") -> list[str]:
    diffs = []
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key), new.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            diffs += _differences(a, b, f"{prefix}{key}.")
        elif a != b:
            diffs.append(f"{prefix}{key}: {a!r} there, {b!r} now")
    return diffs
