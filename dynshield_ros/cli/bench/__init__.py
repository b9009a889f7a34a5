"""Benchmarks: `dynshield bench <name>` runs `dynshield_ros.cli.bench.<name>.main(argv)`; last line one JSON object."""
from __future__ import annotations

import datetime
import os
import platform


def run_record() -> dict:
    """Where, when and with which code a benchmark ran, for its JSON line: a figure is only
    comparable with one measured on the same code, machine and load."""
    import torch  # noqa: PLC0415

    from ...core.config import code_version  # noqa: PLC0415

    return {"code_version": code_version(), "torch": torch.__version__, "cpus": os.cpu_count(),
            "machine": platform.processor() or platform.machine(),
            "utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "load_avg_1min": round(os.getloadavg()[0], 2)}
