"""``fta-hil bench sensors --quick``, run whole in process: every figure of both tables."""

from __future__ import annotations

import math

import pytest

from fta_hil.bench.sensors import run_bench_sensors


def test_bench_sensors_quick_prints_the_bands_and_the_tick_cost() -> None:
    """The band of the sign laws grows with the attitude noise and with the delay (about one
    g h more per tick of delay), the gyro changes nothing (the firmware flies attitudes only),
    ten ticks of delay keep the fleet above 0.1 rad, and both lockstep fleets equal the
    reference bit for bit; the speeds are figures (printed), not asserted here."""
    lines: list[str] = []
    figs = run_bench_sensors(quick=True, out=lines.append)
    text = "\n".join(lines)
    rows = {r["case"]: r for r in figs["band"]}
    assert list(rows) == ["truth (no model)", "attitude noise 0.01 rad",
                          "gyro 0.005 rad/s + bias 0.002", "delay 1 tick", "delay 3 ticks",
                          "delay 10 ticks", "paper-global-noisy (all)"]
    truth = rows["truth (no model)"]
    assert truth["band_max_rad"] == pytest.approx(0.0102, abs=5e-4)
    assert truth["estimate_error_mean_rad"] == 0.0 and truth["band_ratio"] == 1.0
    gyro = rows["gyro 0.005 rad/s + bias 0.002"]
    assert gyro["band_max_rad"] == truth["band_max_rad"]
    assert gyro["estimate_error_mean_rad"] < 1e-7  # the truth itself: arccos of q.q rounded
    delays = [rows[c]["band_max_rad"] for c in ("delay 1 tick", "delay 3 ticks", "delay 10 ticks")]
    assert truth["band_max_rad"] < delays[0] < delays[1] < delays[2]
    for d, band in zip((1, 3, 10), delays, strict=True):  # ~ (1 + 1.45 d) g h, g h = 0.01 rad
        assert band == pytest.approx(0.0102 + 0.0143 * d, rel=0.1)
    assert rows["delay 10 ticks"]["settled_s"] is None
    att = rows["attitude noise 0.01 rad"]
    assert 2.0 < att["band_ratio"] < 5.0
    assert att["estimate_error_mean_rad"] == pytest.approx(0.016, rel=0.1)  # 2 sigma sqrt(2/pi)
    noisy = rows["paper-global-noisy (all)"]
    assert noisy["band_ratio"] > 5.0 and noisy["settled_s"] == pytest.approx(1.97, abs=0.05)
    tick = figs["tick"]
    assert tick["equal_off"] is True and tick["equal_on"] is True
    for k in ("agent_ticks_per_s_off", "agent_ticks_per_s_on", "plant_step_us", "sensor_sample_us"):
        assert math.isfinite(tick[k]) and tick[k] > 0
    assert "agent-ticks/s" in text and "Sensor.sample" in text and "never" in text
