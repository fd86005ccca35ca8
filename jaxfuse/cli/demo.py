"""``jaxfuse demo [--out DIR]``: the built-in synthetic demo."""

from __future__ import annotations

import time
from pathlib import Path


def add_arguments(parser) -> None:
    parser.add_argument("--out", type=Path, default=Path("jaxfuse-demo"),
                        help="output folder for figures (PNG) and metrics.json "
                             "(default: ./jaxfuse-demo)")


def run(args) -> int:
    from jaxfuse.demo import run_demo

    start = time.perf_counter()
    run_demo(args.out)
    print(f"wrote figures and metrics.json to {args.out}/ in "
          f"{time.perf_counter() - start:.1f} s")
    return 0
