"""The Foxglove view of a run: what is shown and recorded (:mod:`.plan`), the channels and the
messages a frame becomes (:mod:`.channels`), where they go (:mod:`.sink`: an MCAP file, a
WebSocket server on 127.0.0.1), a run's MCAP from its trajectory (:mod:`.replay`) and the live
source that reads a fleet's ground-station port (:mod:`.live`). docs/live.md."""
