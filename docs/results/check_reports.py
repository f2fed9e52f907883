"""Every committed report regenerates bit for bit from its committed store alone.

    python docs/results/check_reports.py [FOLDER ...]      # default: every docs/results/*/ with a summary.json

For each folder holding a store (results.sqlite) and its report, `orad report FOLDER/results.sqlite` is run
from the repository root (summary.json records the store's path as given) into a temporary folder with the
lambda selection the committed summary.json records (the default, or `--select first-seed`, or `--lambda L`:
the command each folder's README gives), and every file it writes is compared byte for byte with the committed
one, PNGs included. Exits 1 naming each file that differs, is missing, or is left from an
older report, with the command that brings the folder up to date; CI runs it (`make check-results`).
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

from orad.report import REPORT_FILES

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "docs" / "results"


def selection_options(folder: Path) -> list[str]:
    """The `orad report` options of the lambda selection the folder's committed summary.json was made with
    (none without a summary.json: its report is then missing whatever the selection)."""
    path = folder / "summary.json"
    summary = json.loads(path.read_text()) if path.is_file() else {}
    if summary.get("lambda_selection") == "fixed":
        return ["--lambda", f"{summary['protocol']['lambda_fixed']:g}"]
    if summary.get("lambda_selection") == "first-seed":
        return ["--select", "first-seed"]
    return []


def check(folder: Path, options: list[str], root: Path = ROOT) -> list[str]:
    """The problems of one folder's report ([] when it regenerates exactly), made with `options`. `folder` is
    relative to `root`, where `orad report` runs (summary.json records the store's path as given)."""
    store = folder / "results.sqlite"
    if not (root / store).is_file():
        return [f"{folder}: no results.sqlite"]
    with tempfile.TemporaryDirectory(prefix="orad-report-") as out:
        done = subprocess.run([sys.executable, "-m", "orad.cli", "report", str(store), "--out", out, *options],
                              capture_output=True, text=True, cwd=root)
        if done.returncode != 0:
            return [f"{folder}: `orad report` failed: {done.stderr.strip()}"]
        problems = []
        for name in REPORT_FILES:
            fresh, committed = Path(out) / name, root / folder / name
            if fresh.is_file() and not committed.is_file():
                problems.append(f"{folder / name}: missing (the report writes it)")
            elif committed.is_file() and not fresh.is_file():
                problems.append(f"{folder / name}: left from an older report (this store's report has none)")
            elif fresh.is_file() and committed.read_bytes() != fresh.read_bytes():
                problems.append(f"{folder / name}: differs from the report regenerated from {store}")
        return problems


def check_folders(folders: list[Path], root: Path = ROOT) -> int:
    """Check each folder (relative to `root`) and say what it found: 1 if any report does not regenerate."""
    failed = False
    for folder in folders:
        options = selection_options(root / folder)
        problems = check(folder, options, root)
        if problems:
            failed = True
            print("\n".join(problems), file=sys.stderr)
            print(f"  bring it up to date: orad report {folder / 'results.sqlite'} --out {folder}"
                  + "".join(" " + o for o in options), file=sys.stderr)
        else:
            print(f"{folder}: the report regenerates bit for bit from its store")
    return 1 if failed else 0


def main(argv: list[str]) -> int:
    outside = [a for a in argv if not Path(a).resolve().is_relative_to(ROOT)]
    if outside:
        print(f"not inside the repository {ROOT}: {', '.join(outside)}", file=sys.stderr)
        return 2
    folders = [Path(a).resolve().relative_to(ROOT) for a in argv] or sorted(
        p.parent.relative_to(ROOT) for p in RESULTS.glob("*/summary.json"))
    if not folders:
        print("no report folders found", file=sys.stderr)
        return 2
    return check_folders(folders)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
