"""numpy implementations of jaxfuse's kernels, written independently of the JAX code.

The tests' oracle (``tests/``) and the speed benchmarks' baseline (``benchmarks/``);
not part of the installed package.
"""
