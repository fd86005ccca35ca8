"""Sensor formats against the shared real data: the numbers in benchmarks/io_formats.md.

    python benchmarks/io_formats.py [--data ../shared/data] [--repeat 30] [--old REV]

1. Velodyne (velodyne-decoder): the VLP-16 bag's last rotation against nebula's PCD
   (share of the PCD's points within 1 cm), and the time to decode the bag's packets,
   beside jaxfuse's own VLP-16 decoder as it was at git revision ``--old`` (default
   c0be004, the last one with it; loaded from git history, skipped without git).
2. Ouster (ouster-sdk): the pcap's frame against the decoded .npz (largest error).
3. PCD: jaxfuse's reader and pypcd4 on the cases of tests/test_io_pcd.py (real files,
   truncated and damaged files, PCL's multi-count layout) and their read times.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree


def _median_ms(call, repeat: int) -> float:
    call()
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.median(times))


def _old_decoder(rev: str):
    """``jaxfuse/io/_velodyne.py`` at ``rev``, as a module of jaxfuse.io (or None)."""
    import subprocess
    import types

    repo = Path(__file__).resolve().parents[1]
    try:
        source = subprocess.run(["git", "show", f"{rev}:jaxfuse/io/_velodyne.py"], cwd=repo,
                                capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    module = types.ModuleType("jaxfuse.io._velodyne_old")
    module.__package__ = "jaxfuse.io"
    sys.modules[module.__name__] = module  # dataclasses look their module up there
    exec(compile(source, f"{rev}:jaxfuse/io/_velodyne.py", "exec"), module.__dict__)
    return module


def velodyne(data: Path, repeat: int, old_rev: str) -> None:
    from jaxfuse import io

    bag = data / "velodyne_vlp16" / "1673400471837873222"
    calib = data / "velodyne_vlp16" / "VLP16_calibration.yaml"
    ref = io.read_pcd(data / "velodyne_vlp16" / "1673400472138016708.pcd")
    for name, c in (("nebula's calibration file", calib), ("library's VLP-16 table", None)):
        scans = io.read_velodyne_bag(bag, calibration=c)
        err, _ = cKDTree(scans[-1].points).query(ref.points)
        print(f"VLP-16 bag, last of {len(scans)} rotations, {name}: "
              f"{np.mean(err < 0.01):.4f} of the PCD's {len(ref)} points within 1 cm")
    scans = io.read_velodyne_bag(bag, calibration=calib)
    packets, stamps = scans._packets, scans._stamps
    table = io.read_velodyne_calibration(calib)  # read once, as VelodyneScans does
    ms = _median_ms(lambda: io.decode_velodyne_packets(packets, stamps, calibration=table),
                    repeat)
    print(f"decode {len(packets)} packets (one cloud, numpy in and out), velodyne-decoder: "
          f"{ms:.1f} ms")
    old = _old_decoder(old_rev)
    if old is not None:
        table = old.Vlp16Calibration.default()  # equal to nebula's file (no offsets)
        old_ms = _median_ms(lambda: old.decode_vlp16_packets(packets, table,
                                                             packet_stamps_ns=stamps), repeat)
        cloud = old.decode_vlp16_packets(packets, table, min_range=0.5, packet_stamps_ns=stamps)
        last, _ = old.split_rotations(cloud)
        err, _ = cKDTree(last[-1].points).query(ref.points)
        print(f"  jaxfuse's own VLP-16 decoder at {old_rev}: {old_ms:.1f} ms; its last full "
              f"rotation: {np.mean(err < 0.01):.4f} of the PCD's points within 1 cm")


def ouster(data: Path) -> None:
    from jaxfuse import io

    stem = data / "ouster_os1_32" / "OS-1-32-G_v2.1.1_1024x10"
    frames = io.read_ouster_pcap(f"{stem}.pcap", f"{stem}.json")
    ref = np.load(f"{stem}.npz")["xyz"].reshape(-1, 3)
    cloud = frames[0]
    err = np.abs(cloud.points - ref[cloud.index]).max()
    print(f"Ouster {frames.model}: {len(frames)} frame, {len(cloud)} returns, largest "
          f"|xyz - npz| = {err:.2e} m")


def _pcd_cases(folder: Path, data: Path) -> dict:
    import lzf
    import pypcd4

    from jaxfuse.io import write_pcd

    rng = np.random.default_rng(0)
    xyz = (rng.integers(-8, 8, (40, 3)) / 4).astype(np.float32)
    write_pcd(folder / "good.pcd", xyz, fields={"intensity": np.ones(40, np.float32)})
    good = (folder / "good.pcd").read_bytes()
    pypcd4.PointCloud.from_path(folder / "good.pcd").save(
        folder / "gc.pcd", encoding=pypcd4.Encoding.BINARY_COMPRESSED)
    gc = (folder / "gc.pcd").read_bytes()
    head, body = gc.split(b"DATA binary_compressed\n", 1)
    header = "SIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {w}\nHEIGHT 1\nPOINTS {w}\nDATA ascii\n"
    normal = np.arange(12, dtype=np.float32).reshape(4, 3)
    raw = b"".join(np.ascontiguousarray(a).tobytes() for a in (*np.zeros((3, 4), np.float32),
                                                               normal))
    packed = lzf.compress(raw)
    cases = {
        "binary, truncated": good[:-7],
        "unknown encoding": good.replace(b"DATA binary", b"DATA binary_lz4"),
        "not a PCD": b"\x00\x01garbage" * 100,
        "no x field": ("FIELDS a y z\n" + header.format(w=1) + "1 2 3\n").encode(),
        "ascii, 2 of 3 points": ("FIELDS x y z\n" + header.format(w=3) + "1 2 3\n4 5 6\n"
                                 ).encode(),
        "compressed, truncated": gc[:-10],
        "compressed, corrupt": head + b"DATA binary_compressed\n" + body[:8]
        + bytes([255]) * (len(body) - 8),
        "compressed normal[3] (PCL layout)": (
            b"FIELDS x y z normal\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 3\nWIDTH 4\n"
            b"HEIGHT 1\nPOINTS 4\nDATA binary_compressed\n"
            + np.array([len(packed), len(raw)], "<u4").tobytes() + packed),
    }
    paths = {}
    for i, (name, blob) in enumerate(cases.items()):
        paths[name] = folder / f"case{i}.pcd"
        paths[name].write_bytes(blob)
    return paths


def _outcome(call) -> str:
    try:
        result = call()
    except Exception as err:  # noqa: BLE001 - we report whatever each library raises
        text = str(err)
        lines = len(text.splitlines())
        return f"{type(err).__name__}{' (' + str(lines) + ' lines)' if lines > 1 else ''}: " \
            f"{text.splitlines()[0][:70] if text else ''}"
    return f"no error: {result}"


def pcd(data: Path, repeat: int) -> None:
    import pypcd4

    from jaxfuse.io import read_pcd

    def ours(path):
        pc = read_pcd(path)
        return f"{len(pc)} points" + (f", normal[0] = {pc.fields['normal'][0].tolist()}"
                                      if "normal" in pc.fields else "")

    def theirs(path):
        pc = pypcd4.PointCloud.from_path(path)
        names = pc.fields
        normal = [n for n in names if n.startswith("normal")]
        return f"{len(pc.pc_data)} points, fields {','.join(names)}" + (
            f", normal[0] = {[float(pc.pc_data[n][0]) for n in normal]}" if normal else "")

    with tempfile.TemporaryDirectory() as tmp:
        for name, path in _pcd_cases(Path(tmp), data).items():
            print(f"PCD {name}:\n  jaxfuse: {_outcome(lambda: ours(path))}\n"
                  f"  pypcd4:  {_outcome(lambda: theirs(path))}")
    for path in (data / "opencalib/auto_calib/calib.pcd",
                 data / "velodyne_vlp16/1673400472138016708.pcd"):
        a = read_pcd(path)
        b = pypcd4.PointCloud.from_path(path).pc_data
        same = all(np.array_equal(b[n][np.isfinite(b["x"])], a.fields[n]) for n in a.fields)
        t_ours = _median_ms(lambda: read_pcd(path), repeat)
        t_theirs = _median_ms(lambda: pypcd4.PointCloud.from_path(path), repeat)
        print(f"PCD {path.name}: same values: {same}; read {t_ours:.1f} ms (jaxfuse) vs "
              f"{t_theirs:.1f} ms (pypcd4)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    default = os.environ.get("JAXFUSE_DATA", str(Path(__file__).resolve().parents[1].parent
                                                  / "shared" / "data"))
    parser.add_argument("--data", type=Path, default=Path(default))
    parser.add_argument("--repeat", type=int, default=30)
    parser.add_argument("--old", default="c0be004", metavar="REV",
                        help="git revision holding jaxfuse's own VLP-16 decoder")
    args = parser.parse_args()
    velodyne(args.data, args.repeat, args.old)
    ouster(args.data)
    pcd(args.data, args.repeat)


if __name__ == "__main__":
    main()
