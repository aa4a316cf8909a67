"""fta-hil: finite-time attitude synchronization, simulated and over a hardware-in-the-loop bridge."""

import bridge.accel  # noqa: F401  (first: compiled hot path or pure Python, see bridge.accel)

__all__ = ["__version__"]


def __getattr__(name: str) -> str:
    """``__version__``, read from the installed metadata on first use (importlib.metadata
    costs every process ~70 ms at import; only ``--version`` needs it)."""
    if name != "__version__":
        raise AttributeError(f"module 'fta_hil' has no attribute {name!r}")
    from importlib.metadata import PackageNotFoundError, version

    try:
        v = version("fta-hil")
    except PackageNotFoundError:  # running from a source tree without installation
        v = "0.0.0+src"
    globals()["__version__"] = v
    return v
