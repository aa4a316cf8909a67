"""``fta-hil bench firmware`` measures both interpreters and finds no retained allocation."""

from __future__ import annotations

import math

from bridge.accel import status
from fta_hil.bench.firmware import micropython_binary, run_bench_firmware


def test_bench_firmware_quick() -> None:
    lines: list[str] = []
    figs = run_bench_firmware(quick=True, out=lines.append)
    for key in ("p1_d0", "p1_d1", "p1_d2", "p2_d0"):
        assert figs[f"{key}_cpython_net_bytes_per_tick"] == 0.0  # nothing retained per tick
        assert 0.0 < figs[f"{key}_cpython_control_us"] < 1000.0
        assert figs[f"{key}_cpython_tick_us"] > figs[f"{key}_cpython_control_us"]
        if micropython_binary() is not None:
            assert 0.0 < figs[f"{key}_micropython_control_us"] < 10_000.0
            # boxed floats: some heap per tick, bounded (no growth with the tick count)
            assert 0.0 < figs[f"{key}_micropython_heap_bytes_per_tick"] < 50_000.0
        else:
            assert math.isnan(figs[f"{key}_micropython_control_us"])
        # the compiled firmware is timed too where this install is compiled (no speed claim
        # here: that is the benchmark's to print)
        assert (f"{key}_compiled_tick_us" in figs) == status()["compiled"]
        if status()["compiled"]:
            assert 0.0 < figs[f"{key}_compiled_control_us"] < figs[f"{key}_compiled_tick_us"]
    assert any("protocol 1 sign, implicit SO(3)" in line for line in lines)
