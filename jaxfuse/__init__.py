"""jaxfuse: pure, differentiable JAX kernels for fusing lidar with cameras."""

from .geometry import PinholeCamera as PinholeCamera

__version__ = "0.1.0"
