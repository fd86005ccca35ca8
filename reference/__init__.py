"""numpy implementations of jaxfuse's kernels, written independently of the JAX code,
and the evaluation protocols and data layouts built from the shared data.

The tests' oracle (``tests/``) and the benchmarks' baseline (``benchmarks/``); not part
of the installed package.
"""
