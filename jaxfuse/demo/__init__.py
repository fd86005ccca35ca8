"""The built-in demo: synthetic scenes with exact ground truth, run end to end.

Each section is a module of this package with ``run(out: Path) -> dict`` that writes
its figures (PNG) into ``out`` and returns its metrics (JSON-serialisable) plus a
``"summary"`` list of short lines to print.
"""

from __future__ import annotations

import importlib
import time
from pathlib import Path

from .._atomic import write_json

SECTIONS = ["jaxfuse.demo.scene", "jaxfuse.demo.planar", "jaxfuse.demo.upsampling"]


def run_demo(out_dir, *, log=print) -> dict:
    """Run every section, write ``metrics.json`` into ``out_dir``, return the metrics."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    metrics = {}
    for name in SECTIONS:
        start = time.perf_counter()
        section = importlib.import_module(name).run(out)
        section["seconds"] = round(time.perf_counter() - start, 2)
        key = name.rsplit(".", 1)[-1]
        metrics[key] = section
        for line in section.get("summary", []):
            log(f"[{key}] {line}")
    write_json(out / "metrics.json", metrics)
    return metrics
