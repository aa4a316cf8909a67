"""``fta-hil bench sensors``: what the measurement model costs the consensus and the tick.

Two tables (docs/sensors.md):

1. **The band.** The paper's Example 2 (``paper-global``: line 1-2-3, agent 1 linear, 2 and 3
   on the plain sign law, g = 1 rad/s) at the fleet's 100 Hz for 8 s, flown on what
   the vehicles report: the truth, attitude noise alone, gyro noise and bias alone, delays of
   1, 3 and 10 ticks alone, and everything of ``paper-global-noisy``. Per case: the largest and
   the mean pairwise disagreement of the truth over the last quarter (2 s; the band the sign laws
   chatter in), its ratio to the noise-free band, the time the disagreement first stays below
   0.1 rad, and the mean error of the estimate (the angle between what was reported and the
   truth, rad). Computed by the in-process reference (:func:`fta_hil.fleet.launch.reference_for`),
   which a lockstep fleet equals bit for bit: one lockstep fleet of ``paper-global-noisy``
   is launched over loopback to show it (``equal``).
2. **The tick.** The same lockstep fleet over loopback with the model off and with every
   option on, agent-ticks per second side by side (best of 3), and the per-call cost of the
   sensor's sample beside the plant's own step (the floor: the work a tick does anyway).
"""

from __future__ import annotations

import math
import tempfile
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from fta_hil.core import so3
from fta_hil.core.metrics import convergence_time, max_pairwise_disagreement
from fta_hil.core.scenarios import NOISY_SENSOR, build_scenario
from fta_hil.core.sensing import SensorModel
from fta_hil.fleet.launch import measured_arrays, reference_for, run_fleet, sensor_summary
from fta_hil.fleet.plant import Plant
from fta_hil.fleet.sensor import Sensor
from fta_hil.fleet.spec import FleetSpec, PortPlan, spec_from_scenario

__all__ = ["band_table", "run_bench_sensors", "tick_table"]

#: the control period of the fleet (s): its default --rate 100
DT = 0.01
#: the band is measured over this last part of the run
TAIL = 0.25
#: the disagreement the convergence time is read at (rad)
SETTLED_RAD = 0.1


def _cases() -> list[tuple[str, SensorModel]]:
    n = NOISY_SENSOR
    return [
        ("truth (no model)", SensorModel()),
        (f"attitude noise {n.att_noise:g} rad", SensorModel(att_noise=n.att_noise)),
        (f"gyro {n.gyro_noise:g} rad/s + bias {n.gyro_bias:g}",
         SensorModel(gyro_noise=n.gyro_noise, gyro_bias=n.gyro_bias)),
        ("delay 1 tick", SensorModel(delay=1)),
        (f"delay {n.delay} ticks", SensorModel(delay=n.delay)),
        ("delay 10 ticks", SensorModel(delay=10)),
        ("paper-global-noisy (all)", n),
    ]


def _spec(sensor: SensorModel, duration: float | None = None, **kw: Any) -> FleetSpec:
    sc = build_scenario("paper-global-noisy", dt=DT)
    return spec_from_scenario(sc, dt=DT, duration=duration, sensor=sensor, **kw)


def band_table(duration: float = 8.0) -> list[dict[str, Any]]:
    """Table 1 (see the module docstring): one row per case."""
    rows = []
    tail = round(TAIL * duration / DT)
    clean_band = math.nan
    for name, model in _cases():
        spec = _spec(model, duration)
        q = reference_for(spec)
        x = so3.quat_log(q, libm=True)
        dis = np.array([max_pairwise_disagreement(xk) for xk in x])
        settled = convergence_time(np.arange(len(dis), dtype=np.float64) * DT, dis, SETTLED_RAD)
        band = float(np.max(dis[-tail:]))
        if not model.active:
            clean_band = band
        err = 0.0
        if model.active:
            # the attitude estimates depend on q alone (the rates go into the gyro's only)
            summary = sensor_summary(spec, q, measured_arrays(
                spec, q, np.zeros((spec.steps + 1, spec.n, 3))))
            assert summary is not None
            err = summary["estimate_error_mean_rad"]
        rows.append({"case": name, "sensor": model.to_dict(), "band_max_rad": band,
                     "band_mean_rad": float(np.mean(dis[-tail:])),
                     "band_ratio": band / clean_band, "settled_s": settled,
                     "estimate_error_mean_rad": err})
    return rows


def _fleet_rate(spec: FleetSpec, repeats: int) -> tuple[float, bool | None]:
    best = 0.0
    equal = None
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as d:
            res = run_fleet(replace(spec, ports=PortPlan.free(spec.n)), Path(d))
        best = max(best, spec.n * spec.steps / res.summary["workers_stats"][0]["run_s"])
        equal = res.equal_to_reference
    return best, equal


def _per_call(fn: Callable[[int], None], n: int) -> float:
    best = math.inf
    for _ in range(3):
        t0 = time.perf_counter()
        fn(n)
        best = min(best, time.perf_counter() - t0)
    return best / n


def tick_table(steps: int, repeats: int = 3, calls: int = 20000) -> dict[str, Any]:
    """Table 2 (see the module docstring)."""
    off, eq_off = _fleet_rate(_spec(SensorModel(), steps * DT, tlog=False), repeats)
    on, eq_on = _fleet_rate(_spec(NOISY_SENSOR, steps * DT, tlog=False), repeats)
    plant = Plant((0.3, -0.2, 0.1))
    w = (0.1, -0.2, 0.05)
    m = NOISY_SENSOR
    sensor = Sensor(0, m.att_noise, m.gyro_noise, m.gyro_bias, m.delay, m.seed, plant.q)

    def plant_steps(n: int) -> None:
        for _ in range(n):
            plant.step(DT, w)

    def samples(n: int) -> None:
        q = plant.q
        for k in range(n):
            sensor.sample(k, q, w)

    t_plant = _per_call(plant_steps, calls)
    t_sensor = _per_call(samples, calls)
    return {"steps": steps, "agent_ticks_per_s_off": off, "agent_ticks_per_s_on": on,
            "ratio_on_off": on / off, "equal_off": eq_off, "equal_on": eq_on,
            "plant_step_us": t_plant * 1e6, "sensor_sample_us": t_sensor * 1e6,
            "sensor_over_plant": t_sensor / t_plant}


def run_bench_sensors(*, quick: bool = False, out: Callable[[str], None] = print
                      ) -> dict[str, Any]:
    """Both tables; ``quick``: the band over 4 s (its last 2 s) and 300-tick fleets, once."""
    duration = 4.0 if quick else 8.0
    rows = band_table(duration)
    out(f"paper-global (Example 2, g = 1 rad/s, plain sign), {1 / DT:g} Hz, {duration:g} s, on what "
        f"the vehicles report; band = pairwise disagreement of the truth over the last "
        f"{TAIL * duration:g} s (the reference: a lockstep fleet equals it bit for bit)")
    out(f"  {'case':30s} {'band max':>10} {'band mean':>10} {'x truth':>8} "
        f"{'< 0.1 rad':>10} {'est. error':>10}")
    for r in rows:
        st = "never" if r["settled_s"] is None else f"{r['settled_s']:.2f} s"
        out(f"  {r['case']:30s} {r['band_max_rad']:10.4f} {r['band_mean_rad']:10.4f} "
            f"{r['band_ratio']:8.2f} {st:>10} {r['estimate_error_mean_rad']:10.4f}")
    tick = tick_table(300 if quick else 3000, repeats=3,
                      calls=5000 if quick else 50000)
    out("")
    out(f"lockstep fleet, paper-global, loopback, 1 worker, {tick['steps']} ticks "
        f"(best of 3): model off {tick['agent_ticks_per_s_off']:.0f} "
        f"agent-ticks/s, every option on {tick['agent_ticks_per_s_on']:.0f} "
        f"(x {tick['ratio_on_off']:.3f}); equal to the reference bit for bit: "
        f"{tick['equal_off']} / {tick['equal_on']}")
    out(f"per call: Sensor.sample (every option) {tick['sensor_sample_us']:.2f} us, "
        f"Plant.step {tick['plant_step_us']:.2f} us (x {tick['sensor_over_plant']:.2f})")
    return {"band": rows, "tick": tick}
