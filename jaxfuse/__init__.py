"""jaxfuse: pure, differentiable JAX kernels for fusing lidar with cameras."""

from ._status import Status as Status
from ._status import status_message as status_message
from .geometry import PinholeCamera as PinholeCamera

__version__ = "0.1.0"
