"""``fta-hil bench fuzz``: a seeded, bounded fuzzer of every input the bridge reads.

Modules: :mod:`.frames` (MAVLink frames, their mutations and the oracle), :mod:`.udp` (the
vehicle's links and the offboard link), :mod:`.can`, :mod:`.zenoh`, :mod:`.fleet` (the fuzzed
lockstep fleet), :mod:`.report` (what a target reports) and :mod:`.run` (the whole run,
:func:`~fta_hil.fuzz.run.run_fuzz`).

Targets, each over its real transport (loopback only):

* ``vehicle/offboard`` and ``vehicle/gcs`` -- a :class:`bridge.mavlink.vehicle.MavlinkVehicle`'s two UDP
  ports; ``offboard-link`` -- a :class:`bridge.mavlink.offboard.OffboardLink`'s UDP port. Datagrams hold
  one or several MAVLink frames: valid frames of every message id the vehicle handles (PARAM_SET
  with garbage names and values, COMMAND_LONG with random commands and NaN/inf parameters,
  SET_ATTITUDE_TARGET with odd type masks and NaN/inf rates, FILE_TRANSFER_PROTOCOL payloads,
  MISSION_REQUEST_LIST, PARAM_REQUEST_*, HEARTBEAT, other common ids), the same as MAVLink 1 and
  as signed frames, and mutations of them (bit flips, truncation, a lying length byte, a bad
  CRC, unknown incompat flags, a bad magic, a signed flag without its signature, unknown
  message ids), random bytes, empty and oversized datagrams (> the 8192 bytes a link reads).
* ``can`` -- a :class:`bridge.mesh.can_bus.CanBus` on python-can's in-process ``virtual``
  interface: valid state and heartbeat frames of neighbours, mutated ones (data bit flips, DLC,
  tail byte, kind, fleet), random ids, standard/remote/error/FD frames.
* ``zenoh/decode`` and ``zenoh/session`` -- random and mutated 40-byte state payloads, straight
  into :func:`bridge.mesh.zenoh_bus.decode_state` and through a real Zenoh session (peer mode,
  multicast scouting off, ``tcp/127.0.0.1`` endpoints) into a :class:`ZenohBus`, DELETE samples
  included.
* ``fleet`` -- a 3-agent lockstep fleet (``paper-global``, implicit step, in-process loopback
  mesh) with fuzz datagrams injected into every vehicle's ground-station port between ticks;
  its trajectory must equal the reference fleet's bit for bit and converge.

Invariants checked as it runs (a violation is recorded, the run continues): no exception escapes
``poll``/``service``/``wait``; no batch takes longer than a bound; every datagram sent is read;
every intact valid frame is received (``counters.received`` and ``by_type`` match what was sent)
and every datagram with a corrupted frame is counted as rejected at least once; every bus input
lands in exactly one counter; the vehicle's parameters stay inside their table's ranges, its
setpoint stays finite, every frame it sends parses cleanly; afterwards clean traffic still works
(PARAM_REQUEST_READ, PARAM_SET, COMMAND_LONG, SET_ATTITUDE_TARGET; a clean CAN/Zenoh state is
delivered; ``wait`` returns in time).

Everything is drawn from ``random.Random(seed)``: one seed, one run (up to Zenoh and kernel
timing, which the counts do not depend on).
"""
