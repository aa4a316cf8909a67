"""``fta-hil bench firmware`` measures both interpreters and finds no retained allocation; its
figures are its parts' sums."""

from __future__ import annotations

import math

from bridge.accel import status
from fta_hil.bench.firmware import (
    _control,
    _make,
    _receive,
    micropython_binary,
    run_bench_firmware,
)

_LAWS = {"p1_d0": (1, 0), "p1_d1": (1, 1), "p1_d2": (1, 2), "p2_d0": (2, 0)}


def test_a_control_is_one_step_of_the_law() -> None:
    """What the benchmark times as a control is one firmware step that moves the command."""
    c = _make(2, 1)
    _receive(c, 7)
    before = c.runs
    _control(c, 7)
    assert c.runs == before + 1 and max(abs(v) for v in c.cmd) > 0.0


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
    for key in _LAWS:
        assert figs[f"{key}_cpython_net_bytes_per_tick"] == 0.0  # nothing retained per tick
        ct, rx = figs[f"{key}_cpython_control_us"], figs[f"{key}_cpython_receive_us"]
        assert 0.0 < ct < 1000.0 and 0.0 < rx < 1000.0  # each measured on its own
        assert figs[f"{key}_cpython_tick_us"] == ct + 4 * rx  # the tick is their sum
        # how its tick compares with one measured elsewhere is the benchmark's to print (a
        # timed comparison here fails whenever another job shares the cores)
        bench_tick = figs[f"{key}_compiled_tick_us" if compiled else f"{key}_cpython_tick_us"]
        assert 0.0 < bench_tick < 1000.0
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
