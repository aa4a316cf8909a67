"""Exception tree of the bridge.

:class:`BridgeError` is the base of every error the bridge raises on purpose. Bad input is a
:class:`ConfigError`, which is also a ``ValueError`` (the builtin a caller would naturally
catch); its message names the field, the offending value and what is allowed. Run-time
failures of a part have their own subclasses of :class:`BridgeError` next to that part (e.g.
:class:`bridge.mesh.base.MeshError`). ``fta_hil.errors.ConfigError`` subclasses this
:class:`ConfigError`, so ``except bridge.errors.ConfigError`` catches the bad input of both
packages.
"""

from __future__ import annotations

__all__ = ["BridgeError", "ConfigError"]


class BridgeError(Exception):
    """Base class of every error raised by the bridge on purpose."""


class ConfigError(BridgeError, ValueError):
    """A configuration value or argument is invalid; the message names the field."""
