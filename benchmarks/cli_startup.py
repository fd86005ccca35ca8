"""CLI start-up with the on-disk compile cache: the first run of a command in a fresh
cache folder against the second run of the same command and shapes.

    python benchmarks/cli_startup.py [--data ../shared/data] [--repeat 3]
        [--commands correct,upsample,calibrate] [--json results.json]

The commands, on the shared frames (``kitti/training`` 000000):

* ``jaxfuse correct ROOT --frame 000000 --out c.npz`` (SGBM + the robust correction);
* ``jaxfuse upsample ROOT/velodyne/000000.bin --factor 10 --out u.npz``;
* ``jaxfuse calibrate ROOT --frame 000000 --out calib.txt`` (KITTI stereo + edges, the
  slow one; exit 3, "not trusted", counts as a finished run).

Each repetition uses a new cache folder (``JAXFUSE_CACHE_DIR``): run 1 compiles and
fills it, run 2 reads it. Also run once with the cache off (``JAXFUSE_CACHE_DIR=''``),
and ``--explain`` prints what the second run still compiled (JAX's cache-miss log).
Wall clock on whatever else the machine runs; ``/proc/loadavg`` is recorded per run.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def load() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def commands(data: Path, out: Path) -> dict:
    root = data / "kitti" / "training"
    return {
        "correct": ["correct", str(root), "--frame", "000000", "--out", str(out / "c.npz")],
        "upsample": ["upsample", str(root / "velodyne" / "000000.bin"), "--factor", "10",
                     "--out", str(out / "u.npz")],
        "calibrate": ["calibrate", str(root), "--frame", "000000", "--out",
                      str(out / "calib.txt")],
    }


def run(argv, cache: str, *, explain: bool = False) -> dict:
    env = dict(os.environ, JAXFUSE_CACHE_DIR=cache, JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO))
    env.pop("XLA_FLAGS", None)
    if explain:
        env["JAX_EXPLAIN_CACHE_MISSES"] = "1"
    before = load()
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "jaxfuse.cli", *argv], env=env,
                          capture_output=True, text=True)
    wall = time.perf_counter() - start
    if proc.returncode not in (0, 3):
        raise RuntimeError(f"jaxfuse {' '.join(argv)} exited {proc.returncode}:\n"
                           f"{proc.stderr[-2000:]}")
    return {"wall_s": round(wall, 2), "load": before, "stderr": proc.stderr}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path,
                        default=Path(os.environ.get("JAXFUSE_DATA", REPO.parent / "shared"
                                                    / "data")))
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--commands", default="correct,upsample,calibrate")
    parser.add_argument("--explain", action="store_true",
                        help="print the second run's compile-cache misses")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="cli_startup_"))
    report = {"load_start": load()}
    try:
        for name in [c for c in args.commands.split(",") if c]:
            argv_ = commands(args.data, work)[name]
            rows = []
            for i in range(args.repeat):
                cache = work / f"cache_{name}_{i}"
                first = run(argv_, str(cache))
                second = run(argv_, str(cache), explain=args.explain)
                shutil.rmtree(cache)
                rows.append({"first_s": first["wall_s"], "second_s": second["wall_s"],
                             "ratio": round(first["wall_s"] / second["wall_s"], 2),
                             "load": [first["load"], second["load"]]})
                print(f"{name} {i + 1}: first {first['wall_s']:.1f} s, second "
                      f"{second['wall_s']:.1f} s: {rows[-1]['ratio']:.1f}x "
                      f"(load {first['load']} / {second['load']})", flush=True)
                if args.explain:
                    misses = [line for line in second["stderr"].splitlines()
                              if "cache miss" in line.lower() or "compil" in line.lower()]
                    print("\n".join(f"    {line[:200]}" for line in misses[:40]))
            off = run(argv_, "")
            ratios = [r["ratio"] for r in rows]
            report[name] = {"runs": rows, "no_cache_s": off["wall_s"],
                            "ratio": {"min": min(ratios), "median": statistics.median(ratios),
                                      "max": max(ratios)}}
            print(f"{name}: second run {min(ratios):.1f}-{max(ratios):.1f}x faster than the "
                  f"first; without the cache {off['wall_s']:.1f} s (load {off['load']})",
                  flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    report["load_end"] = load()
    print(f"load {report['load_start']} at the start, {report['load_end']} at the end")
    if args.json:
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
