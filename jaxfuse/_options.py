"""Names of options that the library and its command line share, in a module that
imports nothing: the CLI builds its parsers without importing optimistix and the
calibration code behind them."""

CALIB_OBJECTIVES = ("auto", "stereo", "edges", "stereo+edges", "mi")
"""``calib.calibrate(objective=...)`` and ``jaxfuse calibrate --objective``."""

ERROR_MODEL_NAMES = ("affine-inverse-column", "affine-inverse", "offset", "quadratic")
"""The names of ``planar.ERROR_MODELS``, which ``jaxfuse correct --model`` takes."""
