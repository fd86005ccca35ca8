"""Names of options that the library and its command line share, in a module that
imports nothing: the CLI builds its parsers without importing optimistix and the
calibration code behind them."""

CALIB_OBJECTIVES = ("auto", "stereo", "edges", "stereo+edges", "mi")
"""``calib.calibrate(objective=...)`` and ``jaxfuse calibrate --objective``."""
