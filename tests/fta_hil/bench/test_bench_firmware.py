"""``fta-hil bench firmware`` measures both interpreters and finds no retained allocation; its
figures agree with a tick measured here, apart from the benchmark."""

from __future__ import annotations

import math

from bridge.accel import status
from firmware_model.controller import Controller
from fta_hil.bench.firmware import (
    _control,
    _make,
    _receive,
    _timed,
    micropython_binary,
    run_bench_firmware,
)

_LAWS = {"p1_d0": (1, 0), "p1_d1": (1, 1), "p1_d2": (1, 2), "p2_d0": (2, 0)}


def _tick(c: Controller, k: int) -> None:
    """One tick as the shell runs it: the 4 neighbours' states in, then the control step."""
    _receive(c, k)
    _control(c, k)


def _measured_here(proto: int, disc: int) -> tuple[float, float, float]:
    """(4 receptions, control, whole tick) in us per tick, each the best of 60 batches of 50
    ticks, the three interleaved batch by batch (the best batch is the one no other job on
    the machine slowed down), on the build this process runs."""
    c = _make(disc, proto)
    for k in range(200):
        _tick(c, k)
    rx: list[float] = []
    ct: list[float] = []
    tk: list[float] = []
    k0 = 200
    for _ in range(60):
        rx.append(_timed(_receive, c, k0, 50))
        ct.append(_timed(_control, c, k0, 50))
        tk.append(_timed(_tick, c, k0 + 50, 50))
        k0 += 100
    return min(rx), min(ct), min(tk)


def test_a_reception_is_four_table_updates_that_are_accepted() -> None:
    """What the benchmark times as a reception is real work: every update is accepted."""
    c = _make(0, 1)
    before = c.table.accepted
    _receive(c, 7)
    assert c.table.accepted == before + 4
    _receive(c, 8)
    assert c.table.accepted == before + 8


def test_bench_firmware_quick() -> None:
    lines: list[str] = []
    figs = run_bench_firmware(quick=True, out=lines.append)
    compiled = status()["compiled"]
    for key, (proto, disc) in _LAWS.items():
        assert figs[f"{key}_cpython_net_bytes_per_tick"] == 0.0  # nothing retained per tick
        ct, rx = figs[f"{key}_cpython_control_us"], figs[f"{key}_cpython_receive_us"]
        assert 0.0 < ct < 1000.0 and 0.0 < rx < 1000.0  # each measured on its own
        assert figs[f"{key}_cpython_tick_us"] == ct + 4 * rx  # the tick is their sum
        # measured here, apart from the benchmark: the whole tick is its parts' sum (the
        # parts timed apart miss one call per tick, and the noise of a shared machine)...
        rx4_here, ct_here, tick_here = _measured_here(proto, disc)
        assert 0.8 < tick_here / (ct_here + rx4_here) < 1.4, (key, rx4_here, ct_here, tick_here)
        # ... and the benchmark's tick (a fresh process, same build) is that tick: a mean over
        # its ticks, so never much below the best batch here, and above it by what other jobs
        # on the machine cost it (4x seen on a busy 2-core machine; a unit or count slip is 10x+)
        bench_tick = figs[f"{key}_compiled_tick_us" if compiled else f"{key}_cpython_tick_us"]
        assert 0.5 < bench_tick / tick_here < 10.0, (key, bench_tick, tick_here)
        if micropython_binary() is not None:
            assert 0.0 < figs[f"{key}_micropython_control_us"] < 10_000.0
            assert 0.0 < figs[f"{key}_micropython_receive_us"] < 10_000.0
            # boxed floats: some heap per tick, bounded (no growth with the tick count)
            assert 0.0 < figs[f"{key}_micropython_heap_bytes_per_tick"] < 50_000.0
        else:
            assert math.isnan(figs[f"{key}_micropython_control_us"])
        # the compiled firmware is timed too where this install is compiled (no speed claim
        # here: that is the benchmark's to print)
        assert (f"{key}_compiled_tick_us" in figs) == compiled
        if compiled:
            assert 0.0 < figs[f"{key}_compiled_control_us"] < figs[f"{key}_compiled_tick_us"]
            assert figs[f"{key}_compiled_receive_us"] > 0.0
    assert any("protocol 1 sign, implicit SO(3)" in line for line in lines)
