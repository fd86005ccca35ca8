"""jaxfuse: pure, differentiable JAX kernels for fusing lidar with cameras."""

import importlib

__version__ = "0.1.0"
__all__ = ["PinholeCamera", "Status", "status_message"]

# Imported on first use, so that ``import jaxfuse.cli`` (and ``jaxfuse --help``) does
# not wait half a second for JAX, and an interrupt while JAX loads reaches the CLI.
_LAZY = {"PinholeCamera": ".geometry", "Status": "._status", "status_message": "._status"}


def __getattr__(name: str):
    if name not in _LAZY:
        raise AttributeError(f"module 'jaxfuse' has no attribute {name!r}")
    value = getattr(importlib.import_module(_LAZY[name], __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY})
