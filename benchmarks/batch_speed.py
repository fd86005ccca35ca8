"""Sequence throughput of jaxfuse.batch: ``correct`` and ``upsample`` x10, many frames.

    python benchmarks/batch_speed.py [--frames 500] [--pool 6] [--batch-size 32]
                                     [--chunk-sizes 1,8] [--json results.json]

Every measurement runs in its own process, because XLA's device count
(``--xla_force_host_platform_device_count``) is fixed when JAX starts:

* JAX stage alone (fastest of 5 passes, the variants taken in turn): frames/s of the
  batched kernel (``sharded_map`` over 1 and 2 devices, ``--batch-size`` frames per
  call, each of ``--chunk-sizes`` frames per device and step, results read step by
  step) against a Python loop calling the one-frame functions: jitted once (the
  careful baseline), and as they are, op by op (what a loop over
  ``correct_depth(...)`` does without ``jax.jit``). Compile time separately.
* End to end, with the fastest chunk size of the JAX stage: the host stage (OpenCV
  SGBM stereo for ``correct``; padding the scan for ``upsample``) overlapped with the
  JAX stage by ``jaxfuse.batch.pipeline``, against the serial loop (host stage, then
  the one-frame kernel, frame by frame); and the host stage alone.
* Memory: peak RSS of a streaming run of 100 and of 500 frames, and XLA's temporary
  buffer size of one jitted ``map_chunked`` program over 100 and 500 stacked frames.
  These workers run with ``MALLOC_ARENA_MAX=2``: glibc's per-thread arenas otherwise
  add about 100 MiB of fragmentation that has nothing to do with the sequence length
  (measured for ``correct``: 489, 587, 576, 637 MiB peak for 100, 500, 1000, 2000
  frames; with the setting 516 and 533 MiB for 100 and 500).

The workers leave glibc's allocator as it is, as the CLI does
(``jaxfuse.batch.keep_host_buffers()`` is for large vmapped batches; see its docstring).

The sequence cycles a pool of ``--pool`` distinct ``jaxfuse.sim`` frames (rendering
takes about 2 s a frame, so the 500 frames are the pool repeated). Timings are wall
clock on whatever else the machine is doing: on a shared CPU they are pessimistic.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))  # run from a checkout without installing jaxfuse
UPSAMPLE_FACTOR = 10


# --- the pool of synthetic frames (rendered once, shared with every worker) --------------

def render_pool(path: Path, count: int) -> float:
    from jaxfuse import sim

    start = time.perf_counter()
    frames = sim.simulate(count, seed=0, errors=sim.Errors(disparity_offset_px=1.0))
    f0 = frames[0]
    np.savez(path, left=np.stack([f.left for f in frames]),
             right=np.stack([f.right for f in frames]), K=f0.K, baseline=f0.baseline,
             width=f0.camera.width, height=f0.camera.height,
             T_cam_planar=np.stack([f.T_cam_planar for f in frames]),
             planar=np.stack([f.planar.points for f in frames]),
             planar_valid=np.stack([f.planar.valid for f in frames]),
             rows=len(f0.multibeam.elevations), cols=len(f0.multibeam.azimuths),
             **{f"mb_points_{i}": f.multibeam.points for i, f in enumerate(frames)},
             **{f"mb_ring_{i}": f.multibeam.ring for i, f in enumerate(frames)})
    return time.perf_counter() - start


class Workload:
    """One frame's host stage and JAX kernel, for ``correct`` or ``upsample``."""

    def __init__(self, name: str, pool_path: Path):
        import jax.numpy as jnp

        from jaxfuse.geometry import PinholeCamera

        self.name = name
        pool = np.load(pool_path)
        self.size = len(pool["left"])
        if name == "correct":
            self.left, self.right = pool["left"], pool["right"]
            self.K, self.baseline = pool["K"], float(pool["baseline"])
            self.camera = PinholeCamera.from_matrix(self.K, width=int(pool["width"]),
                                                    height=int(pool["height"]))
            T = pool["T_cam_planar"]
            pts = pool["planar"]
            self.scans = (np.einsum("tij,tnj->tni", T[:, :3, :3], pts)
                          + T[:, None, :3, 3]).astype(np.float32)
            self.scan_valid = pool["planar_valid"]
        else:
            from jaxfuse.batch import choose_capacity

            self.rows, self.cols = int(pool["rows"]), int(pool["cols"])
            self.points = [pool[f"mb_points_{i}"].astype(np.float32) for i in range(self.size)]
            self.rings = [pool[f"mb_ring_{i}"].astype(np.int32) for i in range(self.size)]
            self.capacity = choose_capacity([len(p) for p in self.points], multiple=1024)
        self._jnp = jnp

    def host(self, index: int):
        """The per-frame host stage of frame ``index`` (cycled over the pool)."""
        i = index % self.size
        if self.name == "correct":
            from jaxfuse.stereo import compute_disparity, disparity_to_depth

            depth, _ = disparity_to_depth(compute_disparity(self.left[i], self.right[i]),
                                          focal=float(self.K[0, 0]), baseline=self.baseline)
            return depth, self.scans[i], self.scan_valid[i]
        from jaxfuse.batch import pad_points

        padded = pad_points([self.points[i]], capacity=self.capacity)
        ring = pad_points([self.rings[i]], capacity=self.capacity).values
        return padded.values[0], ring[0], padded.mask[0]

    def kernel(self, *frame):
        """The pure one-frame JAX kernel (what the CLI stores per frame)."""
        if self.name == "correct":
            from jaxfuse.planar import correct_depth

            depth, scan, valid = frame
            res = correct_depth(depth, self.camera, scan, valid)
            return res.depth, res.model.coeffs, res.model.status
        from jaxfuse import range_image as ri

        points, ring, valid = frame
        image = ri.from_points(points, ring=ring, valid=valid, rows=self.rows, cols=self.cols)
        return ri.to_points(ri.upsample(image, factor=UPSAMPLE_FACTOR))


def _stack(frames):
    return tuple(np.stack(x) for x in zip(*frames))


def _materialise(tree) -> float:
    import jax

    return float(sum(np.asarray(leaf).ravel()[:1].astype(np.float64).sum()
                     for leaf in jax.tree_util.tree_leaves(tree)))


def _consume(steps) -> float:
    """Read each step's results as it comes, then drop it (as a writer of one file per
    frame does, and as the loop baselines drop each frame's result)."""
    return sum(_materialise(step) for step in steps)


def _best_rates(passes: dict, frames: int, repeats: int = 5) -> dict:
    """Frames/s of each of ``passes`` (name -> one pass over the sequence): the fastest
    of ``repeats`` passes, taken in turn (one of each, then again), so that a slow spell
    on a shared machine does not fall on one variant only."""
    best = dict.fromkeys(passes, float("inf"))
    for _ in range(repeats):
        for name, one_pass in passes.items():
            t = time.perf_counter()
            one_pass()
            best[name] = min(best[name], time.perf_counter() - t)
    return {name: frames / t for name, t in best.items()}


# --- workers (one process each) -----------------------------------------------------------

def worker_jax_stage(w: Workload, *, frames: int, batch: int, chunks: list[int],
                     loop: bool) -> dict:
    """Host outputs precomputed for the pool; time only the JAX stage."""
    import jax

    from jaxfuse.batch import sharded_map

    host = [w.host(i) for i in range(w.size)]
    batches = [_stack([host[i % w.size] for i in range(s, min(s + batch, frames))])
               for s in range(0, frames, batch)]  # a pool's worth of inputs, cycled
    out = {"devices": len(jax.devices())}
    passes = {}
    for chunk in chunks:
        run = sharded_map(w.kernel, chunk_size=chunk)
        t = time.perf_counter()
        _consume(run.steps(*batches[0]))
        out[f"chunk{chunk}_compile_s"] = time.perf_counter() - t
        passes[f"chunk{chunk}_fps"] = lambda run=run: [_consume(run.steps(*b)) for b in batches]
    if loop:
        single = jax.jit(w.kernel)
        t = time.perf_counter()
        _materialise(single(*host[0]))
        out["loop_compile_s"] = time.perf_counter() - t
        passes["loop_fps"] = lambda: [_materialise(single(*host[i % w.size]))
                                      for i in range(frames)]
    out.update(_best_rates(passes, frames))
    if loop:
        eager_frames = min(frames, 2 * w.size)  # op by op is slow: a few frames suffice
        _materialise(w.kernel(*host[0]))  # warm the per-primitive caches
        out["eager_loop_frames"] = eager_frames
        out.update(_best_rates({"eager_loop_fps": lambda: [
            _materialise(w.kernel(*host[i % w.size])) for i in range(eager_frames)]},
            eager_frames, repeats=1))
    return out


def worker_end_to_end(w: Workload, *, frames: int, batch: int, chunk: int, loop: bool,
                      workers: int) -> dict:
    import jax

    from jaxfuse.batch import pipeline, sharded_map

    host_frames = min(frames, 4 * batch)
    t = time.perf_counter()
    for i in range(host_frames):
        w.host(i)
    host_fps = host_frames / (time.perf_counter() - t)
    run = sharded_map(w.kernel, chunk_size=chunk)
    _materialise(run(*_stack([w.host(0)])))  # compile outside the timing
    t = time.perf_counter()
    for result in pipeline(w.host, lambda b: list(run.steps(*_stack(b))), range(frames),
                           batch_size=batch, workers=workers):
        _materialise(result)
    out = {"devices": len(jax.devices()), "pipelined_fps": frames / (time.perf_counter() - t),
           "host_stage_alone_fps": host_fps, "host_stage_frames": host_frames}
    if loop:
        single = jax.jit(w.kernel)
        _materialise(single(*w.host(0)))
        t = time.perf_counter()
        for i in range(frames):
            _materialise(single(*w.host(i)))
        out["loop_fps"] = frames / (time.perf_counter() - t)
    return out


def worker_memory(w: Workload, *, frames: int, batch: int, chunk: int) -> dict:
    """Peak RSS of a streaming run; XLA temp bytes of a chunked program over ``frames``."""
    import jax

    from jaxfuse.batch import map_chunked, sharded_map

    host = [w.host(i) for i in range(w.size)]
    run = sharded_map(w.kernel, chunk_size=chunk)
    for s in range(0, frames, batch):
        _consume(run.steps(*_stack([host[i % w.size] for i in range(s, min(s + batch, frames))])))
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    specs = [jax.ShapeDtypeStruct((frames, *np.shape(x)), np.asarray(x).dtype) for x in host[0]]
    compiled = jax.jit(lambda *a: map_chunked(w.kernel, *a, chunk_size=chunk)).lower(
        *specs).compile()
    mem = compiled.memory_analysis()
    return {"frames": frames, "peak_rss_mib": peak_mib,
            "malloc_arena_max": os.environ.get("MALLOC_ARENA_MAX"),
            "xla_temp_mib": mem.temp_size_in_bytes / 2**20,
            "xla_argument_mib": mem.argument_size_in_bytes / 2**20}


# --- orchestration ------------------------------------------------------------------------

def _spawn(task: str, workload: str, devices: int, pool: Path, args, **extra) -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO),
               XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
    if task == "memory":
        env["MALLOC_ARENA_MAX"] = "2"
    cmd = [sys.executable, __file__, "--worker", task, "--workload", workload,
           "--pool-file", str(pool), "--frames", str(extra.get("frames", args.frames)),
           "--batch-size", str(args.batch_size),
           "--chunk-size", str(extra.get("chunk", args.chunk_size)),
           "--chunk-sizes", args.chunk_sizes,
           "--workers", str(args.workers)] + (["--loop"] if extra.get("loop") else [])
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if proc.returncode:
        raise RuntimeError(f"worker {task}/{workload}/{devices} failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=500)
    p.add_argument("--pool", type=int, default=6, help="distinct synthetic frames (cycled)")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--chunk-size", type=int, default=8,
                   help="frames per vmap step (end to end, memory)")
    p.add_argument("--chunk-sizes", default="1,8",
                   help="comma list of chunk sizes timed for the JAX stage alone")
    p.add_argument("--workers", type=int, default=2, help="host-stage threads")
    p.add_argument("--workloads", default="correct,upsample")
    p.add_argument("--json", type=Path, help="also write the results here")
    p.add_argument("--worker", help=argparse.SUPPRESS)
    p.add_argument("--workload", help=argparse.SUPPRESS)
    p.add_argument("--pool-file", type=Path, help=argparse.SUPPRESS)
    p.add_argument("--loop", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)

    if args.worker:
        w = Workload(args.workload, args.pool_file)
        common = dict(frames=args.frames, batch=args.batch_size, chunk=args.chunk_size)
        if args.worker == "jax":
            chunks = [int(c) for c in args.chunk_sizes.split(",")]
            res = worker_jax_stage(w, loop=args.loop, frames=args.frames,
                                   batch=args.batch_size, chunks=chunks)
        elif args.worker == "e2e":
            res = worker_end_to_end(w, loop=args.loop, workers=args.workers, **common)
        else:
            res = worker_memory(w, **common)
        print(json.dumps(res))
        return 0

    results = {"settings": {k: getattr(args, k) for k in
                            ("frames", "pool", "batch_size", "chunk_size", "chunk_sizes",
                             "workers")},
               "cpu_count": os.cpu_count(), "load_average_start": os.getloadavg()}
    with tempfile.TemporaryDirectory() as tmp:
        pool = Path(tmp) / "pool.npz"
        results["render_pool_s"] = render_pool(pool, args.pool)
        for name in args.workloads.split(","):
            r = results[name] = {}
            for devices in (1, 2):
                jax_stage = r[f"jax_{devices}dev"] = _spawn("jax", name, devices, pool, args,
                                                            loop=devices == 1)
                best = max(args.chunk_sizes.split(","),
                           key=lambda c: jax_stage[f"chunk{c}_fps"])
                r[f"best_chunk_{devices}dev"] = int(best)
                r[f"e2e_{devices}dev"] = _spawn("e2e", name, devices, pool, args, chunk=best,
                                                loop=devices == 1)
            for frames in (100, 500):
                r[f"memory_{frames}"] = _spawn("memory", name, 1, pool, args, frames=frames,
                                               chunk=r["best_chunk_1dev"])
            for baseline in ("loop", "eager_loop"):
                base_fps = r["jax_1dev"][f"{baseline}_fps"]
                r[f"jax_speedup_vs_{baseline}"] = {
                    f"{d}dev_chunk{c}": r[f"jax_{d}dev"][f"chunk{c}_fps"] / base_fps
                    for d in (1, 2) for c in args.chunk_sizes.split(",")}
            r["e2e_speedup_vs_loop"] = (max(r["e2e_1dev"]["pipelined_fps"],
                                            r["e2e_2dev"]["pipelined_fps"])
                                        / r["e2e_1dev"]["loop_fps"])
            r["peak_rss_ratio_500_vs_100"] = (r["memory_500"]["peak_rss_mib"]
                                              / r["memory_100"]["peak_rss_mib"])
    results["load_average_end"] = os.getloadavg()
    text = json.dumps(results, indent=2)
    print(text)
    if args.json:
        from jaxfuse._atomic import write_text

        write_text(args.json, text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
