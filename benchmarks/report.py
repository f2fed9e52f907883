"""Rewrite one marked section of docs/BENCHMARKS.md, leaving the other benchmarks' sections as they are."""

from __future__ import annotations

import re
from pathlib import Path

HEADER = """# Benchmarks

Every row is produced by a script in `benchmarks/`; each section names its command, machine and date.
Rerun a script to refresh its section (the others are left untouched).
"""


def write_section(path: Path, key: str, title: str, body: str) -> None:
    text = path.read_text() if path.exists() else HEADER
    begin, end = f"<!-- begin {key} -->", f"<!-- end {key} -->"
    section = f"{begin}\n## {title}\n\n{body.strip()}\n{end}"
    pattern = re.compile(re.escape(begin) + r".*?" + re.escape(end), re.S)
    text = pattern.sub(lambda _: section, text) if pattern.search(text) else text.rstrip() + "\n\n" + section + "\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
