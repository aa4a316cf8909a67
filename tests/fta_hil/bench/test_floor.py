"""The CPython reference loop (``fta_hil.bench.floor``): fixed work, the same on MicroPython, and
the ratios the benches print with it."""

from __future__ import annotations

import math
import struct
import subprocess

import pytest

from fta_hil.bench import firmware as bfw
from fta_hil.bench.floor import (
    REFERENCE_ITERATIONS,
    REFERENCE_LOOP,
    in_reference_iterations,
    reference_loop,
    reference_text,
)


def _cpython_loop(n: int) -> float:
    ns: dict[str, object] = {}
    exec(REFERENCE_LOOP, ns)
    fn = ns["reference_loop"]
    assert callable(fn)
    return float(fn(n))


def test_the_loop_does_fixed_finite_work() -> None:
    # x -> (0.999999 x + 0.25) / 2 contracts to 0.25 / (2 - 0.999999): the work cannot be
    # skipped (every iteration changes x until it reaches the fixed point) and stays finite
    assert _cpython_loop(0) == 0.5
    assert _cpython_loop(1) == (0.5 * 0.999999 + 0.25) * 0.5
    assert math.isclose(_cpython_loop(10_000), 0.25 / (2 - 0.999999), rel_tol=1e-12)
    r = reference_loop(repeats=1)
    assert r["iterations"] == REFERENCE_ITERATIONS == 1_000_000 and r["repeats"] == 1.0
    assert math.isclose(r["ns_per_iteration"], r["seconds"] / REFERENCE_ITERATIONS * 1e9)
    assert 1.0 < r["ns_per_iteration"] < 10_000.0
    text = reference_text(r)
    assert text.startswith("CPython reference loop") and "1,000,000 iterations" in text
    assert f"{r['ns_per_iteration']:.1f} ns per iteration" in text
    with pytest.raises(ValueError, match="repeats"):
        reference_loop(repeats=0)


def test_in_reference_iterations_is_time_over_time_per_iteration() -> None:
    ref = {"ns_per_iteration": 50.0}
    assert in_reference_iterations(1e-6, ref) == pytest.approx(20.0)
    assert in_reference_iterations(0.05, ref) == pytest.approx(REFERENCE_ITERATIONS)


@pytest.mark.skipif(bfw.micropython_binary() is None, reason="micropython not installed")
def test_micropython_runs_the_same_loop_to_the_same_bits() -> None:
    mp = bfw.micropython_binary()
    assert mp is not None
    script = REFERENCE_LOOP + "import struct\nprint(struct.pack('<d', reference_loop(1000)).hex())\n"
    p = subprocess.run([str(mp), "-c", script], capture_output=True, text=True, timeout=60,
                       check=False)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == struct.pack("<d", _cpython_loop(1000)).hex()


def test_bench_firmware_gives_each_tick_in_its_interpreters_iterations() -> None:
    figs = {"reference_loop_cpython_ns_per_iteration": 40.0,
            "reference_loop_micropython_ns_per_iteration": 400.0}
    for k, key in enumerate(bfw._NAMES):
        figs[f"{key}_cpython_tick_us"] = 6.0 + k
        figs[f"{key}_micropython_tick_us"] = 40.0 + k
        figs[f"{key}_compiled_tick_us"] = 3.0 + k
    lines: list[str] = []
    bfw._reference_ticks(figs, True, lines.append)
    for k, key in enumerate(bfw._NAMES):
        assert figs[f"{key}_cpython_tick_reference_iterations"] == pytest.approx((6.0 + k) * 25.0)
        assert figs[f"{key}_micropython_tick_reference_iterations"] == pytest.approx((40.0 + k) * 2.5)
        assert figs[f"{key}_compiled_tick_reference_iterations"] == pytest.approx((3.0 + k) * 25.0)
    assert len(lines) == 1 + len(bfw._NAMES) and "CPython compiled" in lines[1]
