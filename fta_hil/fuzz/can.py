"""The CAN target: a :class:`~bridge.mesh.can_bus.CanBus` on python-can's in-process ``virtual``
interface, fed valid, mutated and foreign frames; every frame of the fleet's id space must land
in exactly one counter, and clean traffic must get through afterwards."""

from __future__ import annotations

import random
import struct
import time
import uuid
from collections import Counter
from typing import Any

from fta_hil.fuzz.frames import rand_state
from fta_hil.fuzz.report import BATCH_BOUND_S, TargetReport, check_states, counted_inputs

__all__ = ["fuzz_can"]

_FLEET = 7  # the bus's fleet id


def _can_frames(rng: random.Random, fleet: int) -> tuple[Any, str]:
    """One CAN frame for a bus of ``fleet`` listening to agents 1 and 2 (agent 0 local)."""
    import can

    from bridge.mesh.can_bus import KIND_HEARTBEAT, KIND_STATE, can_id, heartbeat_frame, state_frame

    u = rng.random()
    sender = rng.choice((1, 2, 1, 2, 0, 3, rng.randrange(256)))
    if u < 0.3:
        x = rand_state(rng)
        return state_frame(sender, fleet, rng.randrange(32), rng.randrange(256), x), "state"
    if u < 0.4:
        return heartbeat_frame(sender, fleet, rng.choice((0, 1, 1, 1, rng.randrange(256))),
                               rng.randrange(32)), "heartbeat"
    if u < 0.7:  # mutated state frame
        x = rand_state(rng)
        m = state_frame(sender, fleet, rng.randrange(32), rng.randrange(256), x)
        data = bytearray(m.data)
        kind = rng.choice(("bitflip", "dlc", "tail", "counts", "kind", "fleet"))
        aid = m.arbitration_id
        if kind == "bitflip":
            for _ in range(rng.randrange(1, 4)):
                data[rng.randrange(8)] ^= 1 << rng.randrange(8)
        elif kind == "dlc":
            data = data[: rng.randrange(0, 8)] if rng.random() < 0.7 else data  # short
        elif kind == "tail":
            data[7] = rng.randrange(256)
        elif kind == "counts":
            struct.pack_into("<hhh", data, 0, *(rng.choice((-32768, 32767, -32767, 0,
                                                             rng.randrange(-32768, 32768)))
                                               for _ in range(3)))
        elif kind == "kind":
            aid = can_id(rng.randrange(2, 16), fleet, sender)
        else:
            aid = can_id(KIND_STATE, rng.randrange(256), sender)
        return can.Message(arbitration_id=aid, data=bytes(data), is_extended_id=True), \
            "mutated_" + kind
    if u < 0.8:
        return can.Message(arbitration_id=rng.randrange(1 << 29), data=rng.randbytes(rng.randrange(9)),
                           is_extended_id=True), "random_id"
    if u < 0.85:
        return can.Message(arbitration_id=rng.randrange(1 << 11), data=rng.randbytes(rng.randrange(9)),
                           is_extended_id=False), "standard_id"
    if u < 0.9:
        return can.Message(arbitration_id=can_id(rng.choice((KIND_STATE, KIND_HEARTBEAT)), fleet,
                                                 sender),
                           is_remote_frame=True, dlc=rng.randrange(9), is_extended_id=True), "remote"
    if u < 0.95:
        return can.Message(arbitration_id=can_id(KIND_STATE, fleet, sender), is_error_frame=True,
                           data=rng.randbytes(rng.randrange(9)), is_extended_id=True), "error"
    return can.Message(arbitration_id=can_id(KIND_STATE, fleet, sender), is_fd=True,
                       data=rng.randbytes(rng.choice((8, 12, 16, 32, 64))), is_extended_id=True), "fd"


def _passes_filter(m: Any, fleet: int) -> bool:
    from bridge.mesh.can_bus import can_id

    mask = (0x1FF << 20) | (0xFF << 8)
    return bool(m.is_extended_id) and ((m.arbitration_id ^ can_id(0, fleet, 0)) & mask) == 0


def _uncounted_heartbeat(m: Any, fleet: int, local: set[int], listened: set[int]) -> bool:
    """Valid heartbeats of a neighbour change liveliness and touch no counter."""
    from bridge.mesh.can_bus import KIND_HEARTBEAT

    if m.is_remote_frame or m.is_error_frame or m.is_fd or not _passes_filter(m, fleet):
        return False
    aid = m.arbitration_id
    sender = aid & 0xFF
    if (aid >> 16) & 0xF != KIND_HEARTBEAT or sender in local or sender not in listened:
        return False
    d = bytes(m.data)
    return len(d) == 2 and d[1] & 0xE0 == 0xC0 and d[0] in (0, 1)


def fuzz_can(frames: int, seed: int, *, batch: int = 256) -> TargetReport:
    """Fuzz a :class:`CanBus` (virtual interface, in process) serving agent 0, neighbours 1, 2."""
    from bridge.mesh.can_bus import CanBus, CanConfig, open_can

    rep = TargetReport("can")
    rng = random.Random(f"can/{seed}")
    channel = "fuzz" + uuid.UUID(int=rng.getrandbits(128)).hex
    bus = CanBus(CanConfig(interface="virtual", channel=channel, fleet_id=_FLEET,
                           heartbeat_thread=False))
    raw = open_can("virtual", channel)
    kinds: Counter[str] = Counter()
    expected = 0
    t0 = time.perf_counter()
    try:
        bus.attach(0, [1, 2])
        tick = 0
        while rep.frames < frames:
            tick += 1
            expected += _can_batch(bus, raw, rng, batch, tick, kinds, rep)
        rep.wall_s = time.perf_counter() - t0
        ctr = bus.counters
        rep.rejects = {k: v for k, v in ctr.items() if k != "accepted"}
        rep.counters = {"accepted": ctr.get("accepted", 0), "counted_expected": expected,
                        **{f"sent.{k}": n for k, n in sorted(kinds.items())}}
        _can_clean_check(bus, raw, tick, rep)
    finally:
        bus.close()
        raw.shutdown()
    return rep


def _can_batch(bus: Any, raw: Any, rng: random.Random, batch: int, tick: int, kinds: Counter[str],
               rep: TargetReport) -> int:
    """Send ``batch`` fuzz frames, poll the bus and wait for ``tick``; check that it counted
    every frame that passed its filter. Returns that number."""
    before = bus.counters
    t_start = time.monotonic()
    n_exp = 0
    for _ in range(batch):
        m, kind = _can_frames(rng, _FLEET)
        raw.send(m)
        kinds[kind] += 1
        rep.frames += 1
        rep.valid_sent += kind in ("state", "heartbeat")
        if _passes_filter(m, _FLEET) and not _uncounted_heartbeat(m, _FLEET, {0}, {1, 2}):
            n_exp += 1
    try:
        check_states(rep, bus.poll(0))
        bus.wait(0, tick, 0.0)
    except Exception as exc:
        rep.fail(f"poll/wait raised {type(exc).__name__}: {exc}")
    counted = counted_inputs(before, bus.counters)
    if counted != n_exp:
        rep.fail(f"batch at frame {rep.frames}: {counted} counted of {n_exp} frames "
                 "that passed the filter")
    if time.monotonic() - t_start > BATCH_BOUND_S:
        rep.fail(f"batch at frame {rep.frames} took {time.monotonic() - t_start:.1f} s")
    raw.recv(0.0)  # the bus's own heartbeats, so the raw queue stays short
    while raw.recv(0.0) is not None:
        pass
    return n_exp


def _can_clean_check(bus: Any, raw: Any, tick: int, rep: TargetReport) -> None:
    """Clean traffic afterwards: sender 1 continues a fresh sequence and is heard; ``wait``
    returns within its timeout."""
    from bridge.mesh.base import INT16
    from bridge.mesh.can_bus import state_frame

    x = (0.3, -0.2, 0.1)
    for k in range(12):
        raw.send(state_frame(1, _FLEET, 100 + k, tick + 1, x))
    deadline = time.monotonic() + 2.0
    got_x = None
    while time.monotonic() < deadline and got_x is None:
        for msg in bus.poll(0):
            if msg.sender == 1 and msg.x == INT16.roundtrip(x):
                got_x = msg.x
    t_w = time.monotonic()
    bus.wait(0, 1 << 40, 0.05)
    if time.monotonic() - t_w > 1.0:
        rep.fail("wait(timeout=0.05) took more than 1 s after the fuzz")
    if got_x is None:
        rep.fail("a clean state from neighbour 1 was not delivered after the fuzz")
    else:
        rep.notes.append("after the fuzz: a clean state from neighbour 1 is delivered; "
                         "wait() returns within its timeout")
