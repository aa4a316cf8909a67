"""Where the view's messages go: one :class:`foxglove.Context` with an MCAP writer and/or a
Foxglove WebSocket server on 127.0.0.1 (never another address). Imports the Foxglove SDK: import
it only to write (the launcher and the command line import :mod:`fta_hil.view.plan`)."""

from __future__ import annotations

from pathlib import Path
from types import TracebackType
from typing import Any

from foxglove.websocket import ServerListener

from fta_hil.errors import ConfigError
from fta_hil.view.channels import STATIC_TOPICS, FleetView, ViewModel
from fta_hil.view.plan import check_mcap_path, check_server_port

__all__ = ["ViewSink"]

#: the only address the server binds
HOST = "127.0.0.1"


class _Subscriptions(ServerListener):
    """The server's listener: a viewer that subscribes to the scene or the verdict gets them
    with the next frame (they are otherwise sent once a simulated second)."""

    def __init__(self, sink: ViewSink) -> None:
        self.sink = sink

    def on_subscribe(self, client: Any, channel: Any) -> None:
        view: FleetView | None = getattr(self.sink, "view", None)  # None: not made yet
        if view is not None and channel.topic in STATIC_TOPICS:
            view.static_due = True  # read by the logging thread at its next frame


class ViewSink:
    """A context for the view's channels, recording to ``mcap`` (None: not recorded) and
    serving on ``ws://127.0.0.1:port`` (None: no server; 0: any free port). Bad values are
    refused before anything opens (:class:`ConfigError` naming ``fields``: the MCAP path's
    option, the port's). Use as a context manager; :attr:`view` is the :class:`FleetView`."""

    def __init__(self, model: ViewModel, *, mcap: Path | None = None, port: int | None = None,
                 fields: tuple[str, str] = ("--mcap", "--port")) -> None:
        if mcap is not None:
            check_mcap_path(mcap, fields[0])
        if port is not None:
            check_server_port(port, fields[1])
        import foxglove
        from foxglove.websocket import Capability

        self.context = foxglove.Context()
        self._writer: Any = None
        self.server: Any = None
        try:
            if mcap is not None:
                self._writer = foxglove.open_mcap(mcap, allow_overwrite=True,
                                                  context=self.context)
            if port is not None:
                try:
                    self.server = foxglove.start_server(
                        name="fta-hil", host=HOST, port=port, context=self.context,
                        capabilities=[Capability.Time], server_listener=_Subscriptions(self))
                except RuntimeError as e:  # taken since the check (another process raced us)
                    raise ConfigError(fields[1], port, "a port free on 127.0.0.1",
                                      str(e)) from None
            self.view = FleetView(model, self.context)
        except BaseException:
            self.close()
            raise

    @property
    def url(self) -> str | None:
        """``ws://127.0.0.1:PORT`` of the server (None: no server)."""
        return None if self.server is None else f"ws://{HOST}:{self.server.port}"

    def broadcast_time(self, t: float) -> None:
        """Tell the viewers the fleet's simulated time ``t`` (s): Foxglove's clock follows it."""
        if self.server is not None:
            self.server.broadcast_time(round(t * 1e9))

    def close(self) -> None:
        """Finish the MCAP (its summary and index) and stop the server; idempotent."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        if self.server is not None:
            self.server.stop()
            self.server = None

    def __enter__(self) -> ViewSink:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
