"""Tests of the sequence benchmark itself (benchmarks/sequence_speed.py): a command's
peak memory is its own, not the benchmark's. It lives beside the benchmark, as
test_calib_eval.py does."""

import subprocess
import sys

import numpy as np
import pytest

from benchmarks import sequence_speed


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_a_child_peak_is_its_own_not_the_forking_process():
    """With 600 MiB held here, a child that allocates 200 MiB peaks near 200 MiB by its
    last VmHWM; wait4's ru_maxrss counts this process's 600 MiB at the fork (which made
    every command of the full benchmark show the same 847 MiB)."""
    held = np.ones(600 << 17)  # 600 MiB of float64, touched
    child = subprocess.Popen([sys.executable, "-c", "import numpy as np, time; "
                              "a = np.ones(200 << 17); time.sleep(1.0)"])
    samples = sequence_speed._sample_rss(child.pid, every_s=0.05)
    child.wait()
    assert held.sum() > 0
    assert 200 <= samples[-1][1] < 400  # the child's own peak (numpy and Python on top)
    assert sequence_speed._steady_rss(samples) < 400
