"""r2diff: R2-Diff motion prediction — the toolchain (data, training, export, evaluation) around the C++ engine."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("r2diff")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"
