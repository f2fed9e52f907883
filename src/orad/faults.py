"""Fault injection for the reliability tests: SIGKILL this process at a named point of its work, or make
training look diverged from a given step.

    ORAD_KILL_AT=fileio.before_rename:2 orad data build ...   # killed just before the 2nd atomic rename

Each `kill_point(name)` counts its hits; when $ORAD_KILL_AT names it (with an optional hit number, default 1)
the process kills itself with SIGKILL there, as a crash or an out-of-memory kill would: no cleanup, no
atexit, no flush. Unset (always, outside tests) a point costs one dictionary lookup.
"""

from __future__ import annotations

import os
import signal
from collections import Counter

_hits: Counter = Counter()


def kill_point(name: str) -> None:
    target = os.environ.get("ORAD_KILL_AT")
    if not target:
        return
    point, _, nth = target.partition(":")
    if point != name:
        return
    _hits[name] += 1
    if _hits[name] == int(nth or 1):
        os.kill(os.getpid(), signal.SIGKILL)


def diverges_by(step: int) -> bool:
    """Whether the tests ask training to look diverged from this step on ($ORAD_NAN_AT_STEP): the divergence
    handling (stop, message, last good checkpoint kept) is then exercised on real training."""
    target = os.environ.get("ORAD_NAN_AT_STEP")
    return bool(target) and step >= int(target)
