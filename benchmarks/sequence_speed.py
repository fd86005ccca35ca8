"""End-to-end speed of the sequence commands, where users see it: the CLI on a recorded
drive, files in and files out.

    python benchmarks/sequence_speed.py [--data ../shared/data] [--short 24] [--long 120]
        [--repeat 3] [--commands upsample,correct,colorize] [--memory 100,500] [--no-stages]
        [--workdir /tmp] [--json results.json]

The drive is a KITTI raw-drive layout (``2011_09_26/2011_09_26_drive_0001_sync`` with
the real raw calibration files) whose frames are the shared KITTI frame
(``kitti/training`` 000000: stereo pair + 64-beam scan), linked once per frame: real
images and a real scan, read from disk every frame as a real drive would be.

* **End to end**: ``jaxfuse upsample DRIVE --factor 10 --out DIR``, ``jaxfuse correct
  DRIVE --out DIR`` and ``jaxfuse colorize DRIVE --out DIR``, each a subprocess with
  default options, on a short and a long
  drive, ``--repeat`` times, short and long in turn. Frames/s *marginal* is
  ``(long - short) / (t_long - t_short)``: start-up, imports and compilation cancel
  out (the runs use no compile cache: ``JAXFUSE_CACHE_DIR=''``). Also the marginal CPU
  time a frame (user + system, from ``wait4``), which another job's load changes less
  than the wall clock: ``cores * 1000 / cpu_ms`` is the rate the pipeline would reach on
  that many idle cores if it kept them all busy. Each run's last line (where its main
  thread waited) is kept.
* **Each stage alone**, in this process, one thread, the same functions the CLI runs
  (median ms a frame): reading the files, ring recovery, the host checks, SGBM stereo
  (the reference for ``correct``: also two SGBM threads at once, as the CLI's two
  loaders run), the JAX stage (the CLI's kernel, batches of 8), dropping empty pixels
  and writing one result (npz, npz deflated, PCD). And the reference for ``upsample``:
  the disk, as ``open().write()`` of the same bytes per frame into files of the same
  folder, without and with ``fsync`` (the page cache, then the device). The reference
  for ``colorize``: the same job as a plain numpy/OpenCV loop in one thread
  (``reference/colorize_numpy.py``: read the scan and the PNG, project, z-buffer,
  colour, write the same PLY), over the same frames, beside each CLI pair.
* **Memory**: each command's peak RSS (its last ``VmHWM``) on drives of ``--memory`` frames, and
  its RSS over the second half of the run (sampled from ``/proc`` every 0.2 s, the
  median): the level a long drive holds, which a brief peak does not move.

Timings are wall clock on whatever else the machine runs; ``/proc/loadavg`` is
recorded before every measurement. On a shared CPU they are pessimistic.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))  # run from a checkout without installing jaxfuse

from reference.kitti_drive import raw_drive  # noqa: E402

COMMANDS = {"upsample": ["--factor", "10"], "correct": [], "colorize": []}
# what each command is timed against beside it (upsample: the disk)
REFERENCES = {"correct": "SGBM alone", "colorize": "the numpy/OpenCV loop"}
FRAME_BYTES = 16_840_000  # an upsample frame of the shared scan: x y z, interpolated, ring,
#                           intensity
_SUMMARY = re.compile(r"(\w+): ([\d.]+) s for (\d+) frames.*; the main thread waiting for "
                      r"frames ([\d.]+) s, jax stage ([\d.]+) s, waiting for writers "
                      r"([\d.]+) s")


def load() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


# --- the references, in their own process, run beside each CLI pair ------------------------

def reference_main(kind: str, data: Path, frames: int, out: Path) -> None:
    """``sgbm``: SGBM + depth on the shared pair ``frames`` times (the images read once);
    ``disk``: ``frames`` files of one upsample frame's bytes written into ``out``, then
    the same with ``fsync``; ``colorize``: the first ``frames`` frames of the drive
    ``data`` coloured into PLY files in ``out`` (:func:`colorize_loop`). Prints one JSON
    line: seconds, and for disk the MB; for the other two the CPU seconds of the loop
    alone (not the imports)."""
    if kind == "colorize":
        print(json.dumps(_timed(lambda: colorize_loop(data, frames, out))))
        shutil.rmtree(out)
        return
    if kind == "sgbm":
        from jaxfuse import io
        from jaxfuse.stereo import compute_disparity, disparity_to_depth

        root = data / "kitti" / "training"
        left = io.read_image(root / "image_2" / "000000.png")
        right = io.read_image(root / "image_3" / "000000.png")
        calib = io.read_kitti_calib(root / "calib" / "000000.txt")
        disparity_to_depth(compute_disparity(left, right), focal=float(calib.K[0, 0]),
                           baseline=calib.baseline)  # warm

        def loop():
            for _ in range(frames):
                disparity_to_depth(compute_disparity(left, right), focal=float(calib.K[0, 0]),
                                   baseline=calib.baseline)

        print(json.dumps(_timed(loop)))
        return
    blob = np.random.default_rng(0).integers(0, 255, FRAME_BYTES, np.uint8)
    out.mkdir(parents=True, exist_ok=True)
    result = {"mb": frames * blob.nbytes / 1e6}
    for sync in (False, True):
        result["fsync_s" if sync else "page_cache_s"] = write_files(out, blob, frames,
                                                                     sync=sync)
    shutil.rmtree(out)
    print(json.dumps(result))


def _timed(fn) -> dict:
    """Wall and CPU seconds (every thread of this process) of ``fn()``."""
    start, cpu = time.perf_counter(), time.process_time()
    fn()
    return {"seconds": time.perf_counter() - start, "cpu_s": time.process_time() - cpu}


def colorize_loop(drive: Path, frames: int, out: Path) -> None:
    """Colour the first ``frames`` frames of a raw drive into ``out`` as a numpy/OpenCV loop
    would: read the scan (``np.fromfile``) and the left PNG (``cv2.imread``), colour
    (``reference.colorize_numpy``), write a binary PLY of the points seen with
    ``io.write_ply`` (numpy records, as ``jaxfuse colorize`` writes them). The
    calibration is read once."""
    import cv2

    from jaxfuse.io import read_kitti_raw_calib, write_ply
    from reference.colorize_numpy import colorize_frame

    calib = read_kitti_raw_calib(drive.parent / "calib_cam_to_cam.txt",
                                 drive.parent / "calib_velo_to_cam.txt")
    K, T = calib.K, calib.T_cam_velo()
    out.mkdir(parents=True, exist_ok=True)
    for i in range(frames):
        scan = np.fromfile(drive / "velodyne_points" / "data" / f"{i:010d}.bin",
                           np.float32).reshape(-1, 4)
        image = cv2.cvtColor(cv2.imread(str(drive / "image_02" / "data" / f"{i:010d}.png")),
                             cv2.COLOR_BGR2RGB)
        mask, rgb = colorize_frame(scan[:, :3], image, T, K)
        write_ply(out / f"{i:010d}.ply", scan[mask, :3],
                  np.clip(np.round(rgb[mask]), 0, 255).astype(np.uint8),
                  intensity=scan[mask, 3])


def write_files(folder: Path, blob: np.ndarray, n: int, *, sync: bool) -> float:
    """Seconds to write ``blob`` into ``n`` new files in ``folder`` (``fsync`` each when
    ``sync``): what the disk takes of a run's output."""
    start = time.perf_counter()
    for i in range(n):
        with open(folder / f"disk_{sync}_{i}.bin", "wb") as f:
            f.write(blob)
            if sync:
                f.flush()
                os.fsync(f.fileno())
    return time.perf_counter() - start


def run_reference(kind: str, data: Path, frames: int, work: Path) -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO))
    before = load()
    proc = subprocess.Popen([sys.executable, __file__, "--reference", kind, "--frames",
                             str(frames), "--data", str(data), "--workdir", str(work)],
                            env=env, stdout=subprocess.PIPE, text=True)
    text = proc.stdout.read()
    _, status, usage = os.wait4(proc.pid, 0)
    if os.waitstatus_to_exitcode(status) != 0:
        raise RuntimeError(f"the {kind} reference failed")
    result = json.loads(text.strip().splitlines()[-1])
    result.setdefault("cpu_s", usage.ru_utime + usage.ru_stime)  # (disk: the process's)
    result["load"] = before
    return result


# --- the CLI, end to end -------------------------------------------------------------------

def run_cli(command: str, drive: Path, out: Path, extra=()) -> dict:
    """One CLI run in a subprocess: wall seconds, peak RSS (MiB), its summary line."""
    env = dict(os.environ, JAXFUSE_CACHE_DIR="", JAX_PLATFORMS="cpu",
               PYTHONPATH=str(REPO))
    env.pop("XLA_FLAGS", None)
    argv = [sys.executable, "-m", "jaxfuse.cli", command, str(drive), "--out", str(out),
            *COMMANDS[command], *extra]
    before = load()
    with tempfile.TemporaryFile("w+") as err:
        start = time.perf_counter()
        proc = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=err)
        rss = _sample_rss(proc.pid)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - start
        proc.returncode = os.waitstatus_to_exitcode(status)
        err.seek(0)
        text = err.read()
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} exited {proc.returncode}:\n{text[-2000:]}")
    match = _SUMMARY.search(text)
    summary = None if match is None else {
        "seconds": float(match[2]), "frames": int(match[3]),
        "waiting for frames": float(match[4]), "jax stage": float(match[5]),
        "waiting for writers": float(match[6])}
    peak = rss[-1][1] if rss else usage.ru_maxrss / 1024  # (the child's own: _sample_rss)
    return {"wall_s": wall, "peak_rss_mib": peak, "summary": summary,
            "user_s": usage.ru_utime, "sys_s": usage.ru_stime, "load": before,
            "steady_rss_mib": _steady_rss(rss)}


def _sample_rss(pid: int, every_s: float = 0.2) -> list:
    """``(RSS, peak RSS)`` (MiB: ``VmRSS``, ``VmHWM``) of process ``pid`` every ``every_s``
    seconds until it exits, sampled by a thread (``/proc``; an empty list elsewhere).
    Filled in while the caller waits. The last ``VmHWM`` is the program's own peak;
    ``wait4``'s ``ru_maxrss`` also counts the RSS this process had when it forked the
    child, which with the stages measured here (about 850 MiB) hid every child's."""
    samples = []

    def poll():
        path = Path(f"/proc/{pid}/status")
        while True:
            try:
                text = path.read_text()
            except OSError:
                return
            kib = {line.split(":")[0]: int(line.split()[1]) for line in text.splitlines()
                   if line.startswith(("VmRSS:", "VmHWM:"))}
            if "VmRSS" not in kib:  # a zombie: exited, not yet waited for
                return
            samples.append((kib["VmRSS"] / 1024, kib.get("VmHWM", 0) / 1024))
            time.sleep(every_s)

    threading.Thread(target=poll, daemon=True).start()
    return samples


def _steady_rss(samples) -> float | None:
    """Median RSS over the second half of a run's samples: the level a long drive holds,
    which a brief peak (the writer queue filling while the disk stalls) does not move."""
    half = [rss for rss, _ in samples[len(samples) // 2:]]
    return statistics.median(half) if half else None


def _spread(values) -> dict:
    return {"min": min(values), "median": statistics.median(values), "max": max(values)}


def end_to_end(command: str, drives: dict, work: Path, data: Path, *, short: int, long: int,
               repeat: int) -> dict:
    """Marginal frames/s and CPU ms a frame of ``command``, and in each repetition, right
    after the CLI pair, its reference on the same number of frames (``correct``: SGBM
    alone; ``upsample``: the disk; ``colorize``: the numpy/OpenCV loop) as a ratio, so
    both see the same load."""
    runs = []
    frames = long - short
    for i in range(repeat):
        pair = {}
        for n in (short, long):
            out = work / f"out_{command}_{n}"
            pair[n] = run_cli(command, drives[n], out)
            shutil.rmtree(out)
        marginal = frames / (pair[long]["wall_s"] - pair[short]["wall_s"])
        cpu = {n: pair[n]["user_s"] + pair[n]["sys_s"] for n in pair}
        cpu_ms = 1e3 * (cpu[long] - cpu[short]) / frames
        row = {"short": pair[short], "long": pair[long], "marginal_fps": marginal,
               "marginal_cpu_ms": cpu_ms}
        if command in REFERENCES:
            ref = (run_reference("sgbm", data, frames, work) if command == "correct" else
                   run_reference("colorize", drives[long], frames, work / "reference"))
            row.update(reference=ref, reference_fps=frames / ref["seconds"],
                       reference_cpu_ms=1e3 * ref["cpu_s"] / frames)
            row["ratio"] = row["reference_fps"] / marginal
            note = (f"; {REFERENCES[command]} {row['reference_fps']:.1f} frames/s, "
                    f"{row['reference_cpu_ms']:.0f} ms of CPU a frame: {row['ratio']:.2f}x "
                    f"(load {ref['load']})")
        else:
            ref = run_reference("disk", data, frames, work / "disk")
            row.update(disk=ref, disk_fps={k: frames / ref[f"{k}_s"]
                                           for k in ("page_cache", "fsync")})
            note = (f"; the disk {row['disk_fps']['page_cache']:.0f} frames/s into the page "
                    f"cache, {row['disk_fps']['fsync']:.0f} fsync'd (load {ref['load']})")
        runs.append(row)
        print(f"  {command} run {i + 1}: {short} frames {pair[short]['wall_s']:.1f} s, "
              f"{long} frames {pair[long]['wall_s']:.1f} s -> {marginal:.1f} frames/s "
              f"marginal, {cpu_ms:.0f} ms of CPU a frame (load {pair[short]['load']} / "
              f"{pair[long]['load']}){note}", flush=True)
    result = {"runs": runs, "marginal_fps": _spread([r["marginal_fps"] for r in runs]),
              "marginal_cpu_ms": _spread([r["marginal_cpu_ms"] for r in runs])}
    if command in REFERENCES:
        result["reference_fps"] = _spread([r["reference_fps"] for r in runs])
        result["ratio"] = _spread([r["ratio"] for r in runs])
        result["cpu_ratio"] = _spread([r["marginal_cpu_ms"] / r["reference_cpu_ms"]
                                       for r in runs])
    else:
        result["disk_fps"] = {k: _spread([r["disk_fps"][k] for r in runs])
                              for k in ("page_cache", "fsync")}
    return result


def memory(command: str, drives: dict, work: Path, lengths) -> dict:
    result = {}
    for frames in lengths:
        out = work / f"mem_{command}_{frames}"
        run = run_cli(command, drives[frames], out)
        shutil.rmtree(out)
        result[frames] = run
        steady = run["steady_rss_mib"]
        print(f"  {command} {frames} frames: peak RSS {run['peak_rss_mib']:.0f} MiB, "
              + ("" if steady is None else f"{steady:.0f} MiB over the run's second half, ")
              + f"{run['wall_s']:.1f} s (load {run['load']})", flush=True)
    return result


# --- each stage alone ----------------------------------------------------------------------

def _median_ms(fn, repeat: int = 15, warm: int = 2) -> float:
    for _ in range(warm):
        fn()
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def _per_frame(ms: float) -> dict:
    return {"ms": round(ms, 2), "fps": round(1e3 / ms, 1)}


def _threads_fps(fn, threads: int, per_thread: int) -> float:
    """Frames/s of ``threads`` threads each calling ``fn`` ``per_thread`` times."""
    fn()
    workers = [threading.Thread(target=lambda: [fn() for _ in range(per_thread)])
               for _ in range(threads)]
    start = time.perf_counter()
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    return threads * per_thread / (time.perf_counter() - start)


def stages(drive: Path, work: Path) -> dict:
    import jax

    from jaxfuse import io
    from jaxfuse import range_image as ri
    from jaxfuse.batch import (NpzOutput, PcdOutput, choose_capacity, frame_mesh, pad_points,
                               sharded_map)
    from jaxfuse.cli._correct_sequence import _canvas, correct_kernel
    from jaxfuse.cli._upsample_sequence import finish_frame, upsample_kernel
    from jaxfuse.stereo import compute_disparity, disparity_to_depth

    out = {"load": load()}
    raw = io.KittiRawDrive(drive, need_right=True)
    fid = raw.frame_ids[0]
    bin_path = drive / "velodyne_points" / "data" / f"{fid}.bin"
    left_path = drive / "image_02" / "data" / f"{fid}.png"
    right_path = drive / "image_03" / "data" / f"{fid}.png"

    # upsample --factor 10 (default: robust, 2048 columns)
    velodyne = io.read_velodyne_bin(bin_path)
    rings = io.recover_rings(velodyne)
    points = np.ascontiguousarray(velodyne[:, :3], np.float32)
    row, rows = ri.sort_rings(points, rings)
    capacity = choose_capacity([int(len(points) * 1.25)], multiple=4096)
    run = sharded_map(upsample_kernel(rows=rows, cols=2048, factor=10, max_std=None,
                                      method="robust"), chunk_size=1, mesh=frame_mesh())
    batch = 8
    p, r, i = (pad_points([a] * batch, capacity=capacity)
               for a in (points, row, np.ascontiguousarray(velodyne[:, 3])))

    def jax_upsample():  # as the CLI runs it, the reflectance carried
        return [tuple(a[t] for a in step) for step in run.steps(p.values, r.values, p.mask,
                                                                 i.values)
                for t in range(len(step[0]))]

    start = time.perf_counter()
    results = jax_upsample()
    compile_s = time.perf_counter() - start
    stored = finish_frame(results[0], cols=2048)
    frame_bytes = sum(a.nbytes for a in stored.values())
    folder = work / "stage_writes"
    folder.mkdir()
    count = iter(range(10**6))

    def write(fmt):
        return lambda: fmt.write(folder / f"{next(count)}{fmt.suffix}", stored)

    up = {
        "read scan (.bin)": _median_ms(lambda: io.read_velodyne_bin(bin_path)),
        "ring recovery": _median_ms(lambda: io.recover_rings(velodyne)),
        "rows + range-image checks": _median_ms(
            lambda: ri.check_scan(points, ri.sort_rings(points, rings)[0], cols=2048)),
        "pad to capacity": _median_ms(lambda: pad_points([points], capacity=capacity)),
        "JAX stage (range image + x10, per frame of 8)": _median_ms(jax_upsample, 7) / batch,
        "drop empty pixels": _median_ms(lambda: finish_frame(results[0], cols=2048)),
        "write npz": _median_ms(write(NpzOutput()), 9),
        "write pcd": _median_ms(write(PcdOutput()), 9),
        "write npz --compress": _median_ms(write(NpzOutput(compress=True)), 3, 1),
    }
    out["upsample"] = {name: _per_frame(ms) for name, ms in up.items()}
    out["upsample_compile_s"] = round(compile_s, 2)
    out["upsample_frame_mb"] = round(frame_bytes / 1e6, 2)

    # the disk: the same bytes per frame, plain writes, then fsync'd
    blob = np.random.default_rng(0).integers(0, 255, frame_bytes, np.uint8)

    def disk(sync: bool, n: int = 40) -> float:
        return n * frame_bytes / write_files(folder, blob, n, sync=sync) / 1e6

    out["disk_mb_s"] = {"page cache": round(disk(False), 0), "fsync": round(disk(True), 0)}
    shutil.rmtree(folder)

    # correct (robust, default model)
    frame = raw[0]
    K, baseline = frame.calib.K, frame.calib.baseline
    h, w = frame.left.shape[:2]
    canvas = _canvas(h, w)

    def stereo():
        depth, _ = disparity_to_depth(compute_disparity(frame.left, frame.right),
                                      focal=float(K[0, 0]), baseline=baseline)
        return depth

    depth = stereo()
    xyz = frame.velodyne[:, :3].astype(np.float64)

    def scan():
        return io.ring_scan(xyz, frame.rings, frame.calib.T_cam_velo())[0]

    scan_cam = scan()
    padded = np.full(canvas, np.nan, np.float32)
    padded[:h, :w] = depth
    intrinsics = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]], np.float32)
    run_c = sharded_map(correct_kernel(canvas=canvas, method="robust", model=None,
                                       max_depth=1000.0), chunk_size=4, mesh=frame_mesh())
    scans = pad_points([scan_cam] * batch, capacity=4096, overflow="truncate")
    depths, intr = np.stack([padded] * batch), np.stack([intrinsics] * batch)

    def jax_correct():
        return [jax.tree_util.tree_map(np.asarray, s)
                for s in run_c.steps(depths, intr, scans.values, scans.mask)]

    start = time.perf_counter()
    step = jax_correct()[0]
    compile_c = time.perf_counter() - start
    result = {"depth": step[0][0][:h, :w], "coeffs": step[1][0], "status": step[2][0],
              "n_pairs": step[3][0], "beyond_range": step[4][0]}
    folder.mkdir()
    count = iter(range(10**6))
    co = {
        "read pair (2 PNG)": _median_ms(lambda: (io.read_image(left_path),
                                                 io.read_image(right_path))),
        "read scan (.bin)": _median_ms(lambda: io.read_velodyne_bin(bin_path)),
        "ring recovery": _median_ms(lambda: io.recover_rings(frame.velodyne)),
        "planar scan (nearest ring, to camera)": _median_ms(scan),
        "SGBM stereo + depth": _median_ms(stereo, 9),
        "JAX stage (correction, per frame of 8)": _median_ms(jax_correct, 9) / batch,
        "write npz": _median_ms(lambda: NpzOutput().write(folder / f"{next(count)}.npz",
                                                          result), 9),
    }
    shutil.rmtree(folder)
    out["correct"] = {name: _per_frame(ms) for name, ms in co.items()}
    out["correct_compile_s"] = round(compile_c, 2)
    out["sgbm_fps"] = {"1 thread": round(1e3 / co["SGBM stereo + depth"], 1),
                       "2 threads": round(_threads_fps(stereo, 2, 8), 1)}
    return out


# --- report --------------------------------------------------------------------------------

def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path,
                        default=Path(os.environ.get("JAXFUSE_DATA", REPO.parent / "shared"
                                                    / "data")))
    parser.add_argument("--short", type=int, default=24)
    parser.add_argument("--long", type=int, default=120)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--commands", default="upsample,correct,colorize")
    parser.add_argument("--memory", default="100,500",
                        help="drive lengths for peak RSS ('' to skip)")
    parser.add_argument("--no-stages", action="store_true")
    parser.add_argument("--workdir", type=Path, default=None)
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--reference", choices=("sgbm", "disk", "colorize"),
                        help=argparse.SUPPRESS)
    parser.add_argument("--frames", type=int, default=0, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.reference:
        reference_main(args.reference, args.data, args.frames, args.workdir)
        return 0
    if not (args.data / "kitti" / "training").is_dir():
        parser.error(f"no KITTI frame under {args.data}: pass --data or set JAXFUSE_DATA")
    commands = [c for c in args.commands.split(",") if c]
    lengths = [int(n) for n in args.memory.split(",") if n]
    report = {"load_start": load(), "cpus": os.cpu_count(), "argv": sys.argv[1:]}
    if args.workdir is not None:
        Path(args.workdir).mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="sequence_speed_", dir=args.workdir))
    try:
        drives = {n: raw_drive(args.data, work / f"drive_{n}", n)
                  for n in sorted({args.short, args.long, *lengths})}
        if not args.no_stages:
            print("each stage alone (one thread, median ms a frame):", flush=True)
            report["stages"] = stages(drives[args.short], work)
            for command in ("upsample", "correct"):
                for name, v in report["stages"][command].items():
                    print(f"  {command}: {name}: {v['ms']:.1f} ms ({v['fps']:.0f} frames/s)")
            print(f"  disk (MB/s): {report['stages']['disk_mb_s']}; an upsample frame is "
                  f"{report['stages']['upsample_frame_mb']} MB; SGBM alone (frames/s): "
                  f"{report['stages']['sgbm_fps']}", flush=True)
        for command in commands:
            print(f"end to end, {command}:", flush=True)
            report[command] = end_to_end(command, drives, work, args.data, short=args.short,
                                         long=args.long, repeat=args.repeat)
            if lengths:
                report[f"{command}_memory"] = memory(command, drives, work, lengths)
        report["load_end"] = load()
        for command in commands:
            res = report[command]
            fps, cpu = res["marginal_fps"], res["marginal_cpu_ms"]
            print(f"{command}: {fps['min']:.1f}-{fps['max']:.1f} frames/s marginal (median "
                  f"{fps['median']:.1f}); {cpu['min']:.0f}-{cpu['max']:.0f} ms of CPU a frame: "
                  f"at most {report['cpus'] * 1e3 / cpu['median']:.0f} frames/s on "
                  f"{report['cpus']} idle cores")
            if command in REFERENCES:
                print(f"{command}: {REFERENCES[command]} {res['reference_fps']['min']:.1f}-"
                      f"{res['reference_fps']['max']:.1f} frames/s beside it; the CLI "
                      f"takes {res['ratio']['min']:.2f}-{res['ratio']['max']:.2f}x its time, "
                      f"{res['cpu_ratio']['min']:.2f}-{res['cpu_ratio']['max']:.2f}x its CPU "
                      "a frame")
            else:
                d = res["disk_fps"]
                print(f"upsample: the disk beside it took {d['page_cache']['min']:.0f}-"
                      f"{d['page_cache']['max']:.0f} frames/s into the page cache, "
                      f"{d['fsync']['min']:.0f}-{d['fsync']['max']:.0f} fsync'd "
                      f"({FRAME_BYTES / 1e6:.2f} MB a frame)")
        for command in commands:
            mem = report.get(f"{command}_memory")
            if mem and len(mem) > 1:
                for key, label in (("peak_rss_mib", "peak RSS"),
                                   ("steady_rss_mib", "RSS over the second half")):
                    lo, hi = mem[min(mem)][key], mem[max(mem)][key]
                    if lo and hi:
                        print(f"{command}: {label} {lo:.0f} MiB ({min(mem)} frames) -> "
                              f"{hi:.0f} MiB ({max(mem)} frames): {100 * (hi / lo - 1):+.1f} %")
        print(f"load {report['load_start']} at the start, {report['load_end']} at the end")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    if args.json:
        args.json.write_text(json.dumps(report, indent=2, default=str) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
