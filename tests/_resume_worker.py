"""A sequence command for tests/test_resume.py to kill and resume: synthetic scans
(deterministic per frame id), projected in batches over the requested devices, stored
through jaxfuse.cli._sequence.
``--slow-writes S`` holds every result S seconds in its temporary file before the
rename, as a slow disk would: killed then, the writer threads are mid-file.
``--hold-from N`` holds frames N.. in their loader until a file ``release`` appears
beside OUT, so that a test's signal lands midway however fast the machine."""

import argparse
import sys
import time
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    from jaxfuse.cli import _sequence

    parser = argparse.ArgumentParser()
    parser.add_argument("out", type=Path)
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument("--slow-writes", type=float, default=0.0)
    parser.add_argument("--hold-from", type=int, default=None,
                        help="frames from this index on wait for a file 'release' beside OUT "
                             "(so a test interrupts the run midway, however fast it runs)")
    _sequence.add_sequence_arguments(parser)
    args = parser.parse_args(argv)
    _sequence.request_devices(args.devices)

    from jaxfuse import _atomic
    from jaxfuse.batch import pad_points, sharded_map

    if args.slow_writes:
        def slow_write_npz(path, *, compress=False, **arrays):
            with _atomic.atomic_path(path, suffix=".npz") as tmp:
                (np.savez_compressed if compress else np.savez)(tmp, **arrays)
                time.sleep(args.slow_writes)  # the file is whole, not yet renamed

        _atomic.write_npz = slow_write_npz
    from jaxfuse.geometry import PinholeCamera, project

    camera = PinholeCamera(fx=721.5, fy=721.5, cx=609.6, cy=172.9, width=1242, height=375)

    def kernel(points, mask):
        proj = project(points, camera)
        return proj.uv, proj.valid & mask

    run = sharded_map(kernel, chunk_size=2, mesh=_sequence.frame_mesh_for(args.devices))

    release = args.out.parent / "release"

    def produce(key):
        while args.hold_from is not None and int(key) >= args.hold_from \
                and not release.exists():
            time.sleep(0.01)
        rng = np.random.default_rng(int(key))
        n = int(rng.integers(50, 120))
        return (rng.normal(size=(n, 3)) * [8, 2, 8] + [0, 0, 12]).astype(np.float32)

    def consume(scans):
        padded = pad_points(scans, capacity=128)
        uv, valid = run(padded.values, padded.mask)
        return [{"uv": uv[t], "valid": valid[t]} for t in range(len(scans))]

    keys = [f"{i:06d}" for i in range(args.frames)]
    config = {"frames": args.frames, "batch_size": args.batch_size}
    try:
        return _sequence.run_frames(args, out=args.out, keys=keys, config=config,
                                    produce=produce, consume=consume)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
