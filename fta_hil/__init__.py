"""fta-hil: finite-time attitude synchronization, simulated and over a hardware-in-the-loop bridge."""

from importlib.metadata import PackageNotFoundError, version

import bridge.accel  # noqa: F401  (first: compiled hot path or pure Python, see bridge.accel)

try:
    __version__ = version("fta-hil")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0+src"

__all__ = ["__version__"]
