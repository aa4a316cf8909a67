"""The Zenoh targets: random and mutated 40-byte state payloads straight into
:func:`bridge.mesh.zenoh_bus.decode_state`, and through a real Zenoh session (peer mode,
multicast scouting off, ``tcp/127.0.0.1`` endpoints) into a :class:`ZenohBus`, DELETE samples
included."""

from __future__ import annotations

import math
import random
import struct
import time
import uuid
from collections import Counter
from typing import Any

from fta_hil.fleet.spec import free_port
from fta_hil.fuzz.frames import rand_state
from fta_hil.fuzz.report import BATCH_BOUND_S, TargetReport, check_states, counted_inputs

__all__ = ["fuzz_zenoh", "fuzz_zenoh_decode"]


def _zenoh_payload(rng: random.Random) -> tuple[bytes, str, int]:
    """A payload for the key of agent 1 or 2 and its label; the int is the key's agent."""
    from bridge.mesh.zenoh_bus import PAYLOAD, encode_state

    key = rng.choice((1, 2))
    u = rng.random()
    x = rand_state(rng)
    good = encode_state(key, rng.randrange(1 << 32), rng.randrange(-(1 << 63), 1 << 63), x)
    if u < 0.3:
        return good, "valid", key
    if u < 0.4:
        return rng.randbytes(rng.randrange(0, 81)), "random", key
    b = bytearray(good)
    kind = rng.choice(("bitflip", "truncate", "extend", "version", "flags", "sender", "nan", "inf",
                       "huge", "range"))
    if kind == "bitflip":
        for _ in range(rng.randrange(1, 5)):
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
    elif kind == "truncate":
        b = b[: rng.randrange(0, len(b))]
    elif kind == "extend":
        b += rng.randbytes(rng.randrange(1, 40))
    elif kind == "version":
        b[0] = rng.choice([v for v in range(256) if v != 1])
    elif kind == "flags":
        b[1] = rng.randrange(1, 256)
    elif kind == "sender":
        struct.pack_into("<H", b, 2, rng.choice([s for s in (0, 1, 2, 3, 65535) if s != key]))
    else:
        v = {"nan": math.nan, "inf": rng.choice((math.inf, -math.inf)), "huge": 1e300,
             "range": math.pi}[kind]
        xs = list(x)
        xs[rng.randrange(3)] = v
        b = bytearray(PAYLOAD.pack(1, 0, key, rng.randrange(1 << 32), 0, *xs))
    return bytes(b), kind, key



def fuzz_zenoh_decode(payloads: int, seed: int) -> TargetReport:
    """Random and mutated payloads straight into :func:`decode_state`: each returns a state or
    raises :class:`PayloadError` (whose ``kind`` is a counter name); nothing else."""
    from bridge.mesh.zenoh_bus import PayloadError, decode_state

    rep = TargetReport("zenoh/decode")
    rng = random.Random(f"zenoh-decode/{seed}")
    kinds: Counter[str] = Counter()
    rej: Counter[str] = Counter()
    ok = 0
    t0 = time.perf_counter()
    for _ in range(payloads):
        data, kind, _ = _zenoh_payload(rng)
        kinds[kind] += 1
        rep.frames += 1
        try:
            decode_state(data)
            ok += 1
        except PayloadError as exc:
            rej[exc.kind] += 1
        except Exception as exc:
            rep.fail(f"decode_state({data.hex()}) raised {type(exc).__name__}: {exc}")
    rep.wall_s = time.perf_counter() - t0
    rep.valid_sent = kinds["valid"]
    rep.rejects = dict(rej)
    rep.counters = {"decoded": ok, **{f"sent.{k}": n for k, n in sorted(kinds.items())}}
    return rep



def fuzz_zenoh(payloads: int, seed: int, *, batch: int = 128) -> TargetReport:
    """Random and mutated payloads (and DELETE samples) through a real Zenoh session into a
    :class:`ZenohBus` serving agent 0 (neighbours 1, 2); each batch must be counted in full."""
    import zenoh

    from bridge.mesh.zenoh_bus import ZenohBus, ZenohConfig, alive_key, state_key

    rep = TargetReport("zenoh/session")
    rng = random.Random(f"zenoh/{seed}")
    fleet = "fuzz" + uuid.UUID(int=rng.getrandbits(128)).hex[:8]
    port = free_port()
    bus = ZenohBus(fleet, ZenohConfig.peer(port), ring_capacity=4 * batch)
    raw: Any = None
    kinds: Counter[str] = Counter()
    try:
        bus.attach(0, [1, 2])
        raw = zenoh.open(ZenohConfig(mode="peer", connect=(f"tcp/127.0.0.1:{port}",)).to_zenoh())
        pubs = {a: raw.declare_publisher(state_key(fleet, a),
                                         congestion_control=zenoh.CongestionControl.BLOCK,
                                         reliability=zenoh.Reliability.RELIABLE) for a in (1, 2)}
        tokens = [raw.liveliness().declare_token(alive_key(fleet, a)) for a in (1, 2)]
        if bus.wait_alive(0, 10.0) != {1, 2}:
            rep.fail("the raw session's agents 1 and 2 never came alive")
            return rep
        probe = _zenoh_probe(bus, pubs)
        base = bus.counters
        t0 = time.perf_counter()
        tick = 0
        while rep.frames < payloads:
            tick += 1
            _zenoh_batch(bus, pubs, rng, min(batch, payloads - rep.frames), tick, kinds, rep)
        rep.wall_s = time.perf_counter() - t0
        ctr = bus.counters
        rep.rejects = {k: v - base.get(k, 0) for k, v in ctr.items() if k != "accepted"}
        rep.counters = {"accepted": ctr.get("accepted", 0) - base.get("accepted", 0),
                        **{f"sent.{k}": n for k, n in sorted(kinds.items())}}
        rep.notes.append(f"{probe} empty probe put(s) before the run (counted as length, "
                         "not in the figures)")
        _zenoh_clean_check(bus, pubs, tick, rep)
        del tokens
    finally:
        bus.close()
        if raw is not None:
            raw.close()
    return rep


def _zenoh_probe(bus: Any, pubs: dict[int, Any]) -> int:
    """Empty puts until the bus's subscriber matches (before that the first samples go
    nowhere), then wait for the probes still in flight; returns how many were put."""
    deadline = time.monotonic() + 10.0
    probe = 0
    while sum(bus.counters.values()) == 0 and time.monotonic() < deadline:
        pubs[1].put(b"")
        probe += 1
        bus.poll(0)
        time.sleep(0.005)
    while sum(bus.counters.values()) < probe and time.monotonic() < deadline:
        bus.poll(0)  # the probes still in flight
        time.sleep(0.001)
    return probe


def _zenoh_batch(bus: Any, pubs: dict[int, Any], rng: random.Random, n: int, tick: int,
                 kinds: Counter[str], rep: TargetReport) -> None:
    """Put ``n`` fuzz payloads (or deletes), poll until the bus counted them all (bounded),
    then ``wait`` for ``tick``."""
    before = bus.counters
    t_start = time.monotonic()
    for _ in range(n):
        if rng.random() < 0.02:
            pubs[rng.choice((1, 2))].delete()
            kinds["delete"] += 1
        else:
            data, kind, key = _zenoh_payload(rng)
            pubs[key].put(data)
            kinds[kind] += 1
            rep.valid_sent += kind == "valid"
        rep.frames += 1
    counted = 0
    while True:
        try:
            check_states(rep, bus.poll(0))
        except Exception as exc:
            rep.fail(f"poll raised {type(exc).__name__}: {exc}")
            break
        counted = counted_inputs(before, bus.counters)
        if counted >= n or time.monotonic() - t_start > BATCH_BOUND_S:
            break
        time.sleep(0.0002)
    if counted != n:
        rep.fail(f"batch at payload {rep.frames}: {counted} counted of {n} sent")
    try:
        bus.wait(0, tick, 0.0)
    except Exception as exc:
        rep.fail(f"wait raised {type(exc).__name__}: {exc}")


def _zenoh_clean_check(bus: Any, pubs: dict[int, Any], tick: int, rep: TargetReport) -> None:
    """Clean afterwards: a fresh stream of sender 2 is heard exactly."""
    from bridge.mesh.zenoh_bus import encode_state

    x = (0.5, 0.25, -0.125)
    for k in range(8):
        pubs[2].put(encode_state(2, (1 << 31) + k, tick + 1, x))
    deadline = time.monotonic() + 5.0
    seen = False
    while time.monotonic() < deadline and not seen:
        seen = any(m.sender == 2 and m.x == x for m in bus.poll(0))
        time.sleep(0.001)
    if not seen:
        rep.fail("a clean state from neighbour 2 was not delivered after the fuzz")
    else:
        rep.notes.append("after the fuzz: a clean state from neighbour 2 is delivered exactly")
