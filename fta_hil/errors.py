"""Exception tree of fta-hil.

Every error raised for bad input names the field, the offending value and the allowed range,
and also inherits the builtin a caller would naturally catch (`ValueError`).
"""

from __future__ import annotations

from pathlib import Path

from bridge.errors import ConfigError as BridgeConfigError

__all__ = ["AttitudeDomainError", "ConfigError", "FtaHilError", "GraphError", "check_writable"]


class FtaHilError(Exception):
    """Base class of every error raised by fta-hil on purpose."""


class ConfigError(FtaHilError, BridgeConfigError):
    """A configuration value is missing, of the wrong type or out of its allowed range (a
    :class:`bridge.errors.ConfigError`, hence a ``ValueError``, too)."""

    def __init__(self, field: str, value: object, allowed: str, why: str = "") -> None:
        self.field = field
        self.value = value
        self.allowed = allowed
        msg = f"{field} = {value!r} is not allowed; allowed: {allowed}"
        if why:
            msg += f" ({why})"
        super().__init__(msg)


class GraphError(ConfigError):
    """A communication graph is malformed or disconnected."""


class AttitudeDomainError(ConfigError):
    """An attitude lies at or beyond the principal branch of log (rotation angle >= pi)."""


class FleetError(FtaHilError, RuntimeError):
    """A fleet could not proceed (a peer did not answer in time, a child process died)."""


def check_writable(path: Path, field: str, allowed: str) -> Path:
    """``path`` once a file can be written there (its folder made, the file opened for
    appending; one created to try is removed again), before anything starts; else
    :class:`ConfigError` naming ``field``, with ``allowed`` and the system's reason."""
    existed = path.exists()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "ab"):
            pass
    except OSError as e:
        raise ConfigError(field, str(path), allowed, e.strerror or str(e)) from None
    if not existed:
        path.unlink()
    return path
