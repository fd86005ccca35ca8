"""One of two processes of a multi-host JAX run on CPU (tests/test_batch.py).

Usage: _multihost_worker.py PROCESS_ID PORT OUT.npz. Each process takes frames
``PROCESS_ID::2`` of the sequence in tests/_sharded_worker.py and runs them through
``sharded_map`` over the global two-process mesh."""

import sys

import jax
import numpy as np


def main(process_id: int, port: int, out_path: str) -> None:
    jax.distributed.initialize(coordinator_address=f"localhost:{port}", num_processes=2,
                               process_id=process_id, initialization_timeout=60)
    from _sharded_worker import kernel, sequence

    from jaxfuse.batch import sharded_map

    values, mask = sequence()
    mine = slice(process_id, None, 2)  # frames 0,2,4,6 / 1,3,5 (+ a repeated pad frame)
    local_values, local_mask = values[mine], mask[mine]
    if len(local_values) < 4:
        local_values = np.concatenate([local_values, local_values[-1:]])
        local_mask = np.concatenate([local_mask, local_mask[-1:]])
    out = sharded_map(kernel, chunk_size=2)(local_values, local_mask)
    np.savez(out_path, processes=jax.process_count(), devices=len(jax.devices()),
             **{k: np.asarray(v) for k, v in out.items()})
    jax.distributed.shutdown()


if __name__ == "__main__":
    main(int(sys.argv[1]), int(sys.argv[2]), sys.argv[3])
