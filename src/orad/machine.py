"""The machine a run trained on, in words: its CPU model (with the x86 family and model numbers, since one
marketing name, "Intel Xeon Processor", covers CPUs of very different speeds), how many of its cores the process
may use, and the accelerator when JAX computes on one. Recorded with each run, so that a training-cost table
never pools the speeds of different machines unawares."""

from __future__ import annotations

import os
import platform
from pathlib import Path


def cpu() -> str:
    """'Intel(R) Xeon(R) Processor @ 2.00GHz (family 6, model 85)'; the platform's name where /proc/cpuinfo
    is not there to read."""
    fields: dict[str, str] = {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if not line.strip() and fields:
                break  # the first processor's block is enough
            key, _, value = line.partition(":")
            fields.setdefault(key.strip(), value.strip())
    except OSError:
        pass
    name = fields.get("model name") or platform.processor() or platform.machine() or "unknown CPU"
    if "cpu family" in fields and "model" in fields:
        name += f" (family {fields['cpu family']}, model {fields['model']})"
    return name


def describe() -> str:
    """'<cpu>, 1 of 2 cores' on a CPU; '<accelerator> (gpu); host <cpu>, ...' when JAX runs on an accelerator."""
    import jax

    total = os.cpu_count() or 1
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else total
    host = f"{cpu()}, {usable} of {total} cores"
    device = jax.devices()[0]
    return host if device.platform == "cpu" else f"{device.device_kind} ({device.platform}); host {host}"
