"""The rigid plant's figures (docs/plant.md): its integrator's conservation and order, the
intermediate-axis flip, how a stiffening rate loop approaches the kinematic plant, the named
scenario ``paper-global-rigid`` beside ``paper-global``, what one plant step costs, rigid
and kinematic side by side with the reference loop (:mod:`fta_hil.bench.floor`) measured in the
same run, and what recording the bodies' rates (trajectory.npz's ``rates``) costs a lockstep
worker's tick.
"""

from __future__ import annotations

import math
import time
import timeit
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from bridge.mavlink.px4_params import RateParams
from fta_hil.bench.floor import in_reference_iterations, reference_loop
from fta_hil.core import so3
from fta_hil.core.metrics import convergence_time, max_pairwise_disagreement
from fta_hil.core.protocols import Discretisation
from fta_hil.core.rigid import rigid_model
from fta_hil.core.scenarios import build_scenario
from fta_hil.core.theory import assess
from fta_hil.fleet.plant import Plant, RigidPlant, rigid_substep

__all__ = ["J_ASYM", "flip_time", "free_drift", "run_bench_plant", "scenario_figures",
           "stiff_loop_errors"]

Matrix3 = tuple[float, float, float, float, float, float, float, float, float]

#: an asymmetric, non-diagonal inertia (kg m^2): principal moments ~0.99, 2.0, 3.0
J_ASYM: Matrix3 = (1.0, 0.1, 0.05, 0.1, 2.0, 0.02, 0.05, 0.02, 3.0)


def free_drift(ds: float, steps: int, J: Matrix3 = J_ASYM) -> tuple[float, float]:
    """Torque-free from ``w0 = (0.3, 1.0, -0.4)`` rad/s: the relative drift of the inertial
    angular momentum ``|R J w - L0| / |L0|`` and of the kinetic energy after ``steps`` sub-steps
    of ``ds`` s (:func:`fta_hil.fleet.plant.rigid_substep`)."""
    Jm = np.array(J).reshape(3, 3)
    Ji = tuple(float(v) for v in np.linalg.inv(Jm).ravel())
    q, w = (1.0, 0.0, 0.0, 0.0), (0.3, 1.0, -0.4)
    L0, E0 = Jm @ np.array(w), 0.5 * np.array(w) @ Jm @ np.array(w)
    for _ in range(steps):
        q, w = rigid_substep(q, w, (0.0, 0.0, 0.0), ds, J, Ji)  # type: ignore[arg-type]
    wv = np.array(w)
    L = so3.quat_to_rotmat(q) @ Jm @ wv
    return (float(np.linalg.norm(L - L0) / np.linalg.norm(L0)),
            float(abs(0.5 * wv @ Jm @ wv - E0) / E0))


def flip_time(axis: int, wobble: float = 1e-3, duration: float = 40.0, ds: float = 0.01
              ) -> tuple[float, float | None]:
    """A spin of 1 rad/s about principal axis ``axis`` of J = diag(1, 2, 3) with ``wobble``
    rad/s on the others, torque-free: the lowest rate on that axis over ``duration`` s and when
    it first went negative (None: never)."""
    J: Matrix3 = (1.0, 0.0, 0.0, 0.0, 2.0, 0.0, 0.0, 0.0, 3.0)
    Ji: Matrix3 = (1.0, 0.0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 1.0 / 3.0)
    w0 = [wobble, wobble, wobble]
    w0[axis] = 1.0
    q, w = (1.0, 0.0, 0.0, 0.0), (w0[0], w0[1], w0[2])
    lo, first = 1.0, None
    for k in range(round(duration / ds)):
        q, w = rigid_substep(q, w, (0.0, 0.0, 0.0), ds, J, Ji)
        lo = min(lo, w[axis])
        if first is None and w[axis] < 0.0:
            first = (k + 1) * ds
    return lo, first


def _angle(a: tuple[float, ...], b: tuple[float, ...]) -> float:
    return 2.0 * math.acos(min(1.0, abs(sum(x * y for x, y in zip(a, b, strict=True)))))


def stiff_loop_errors(gains: Sequence[float] = (0.5, 2.0, 8.0), ticks: int = 200) -> list[float]:
    """The largest attitude difference (rad) between the kinematic plant and rigid plants under
    the same commands (``(sin t, sin 2t, 0.5 sin 3t)`` rad/s held per 10 ms tick), one per loop
    gain MC_*RATE_K in ``gains`` (P = 1, no I or D; J = diag(0.01, 0.02, 0.03) kg m^2, 10 N m,
    a 10 kHz loop: bandwidth 1000 K, 500 K, 333 K rad/s)."""
    h = 0.01
    J: Matrix3 = (0.01, 0.0, 0.0, 0.0, 0.02, 0.0, 0.0, 0.0, 0.03)
    cmds = [(math.sin(k * h), math.sin(2 * k * h), 0.5 * math.sin(3 * k * h)) for k in range(ticks)]
    kin = Plant((0.2, -0.1, 0.3))
    ref = []
    for c in cmds:
        kin.step(h, c)
        ref.append(kin.q)
    errs = []
    axes = ("ROLL", "PITCH", "YAW")
    for K in gains:
        over = {f"MC_{a}RATE_{g}": 0.0 for a in axes for g in ("I", "D")}
        over |= {f"MC_{a}RATE_P": 1.0 for a in axes} | {f"MC_{a}RATE_K": K for a in axes}
        p = RigidPlant((0.2, -0.1, 0.3), J, (10.0, 10.0, 10.0), 100, RateParams(over))
        e = 0.0
        for c, r in zip(cmds, ref, strict=True):
            p.step(h, c)
            e = max(e, _angle(p.q, r))
        errs.append(e)
    return errs


def scenario_figures(name: str, dt: float = 0.01) -> dict[str, Any]:
    """A named scenario at the fleet's default rate through the in-process reference (the
    firmware on the scenario's plant; implicit discretisation): the time the disagreement
    enters 20 g dt for good, the largest over the last second, the final one, and Theorem 1's
    bound (rad, s)."""
    from fta_hil.fleet.launch import reference_for
    from fta_hil.fleet.spec import PortPlan, spec_from_scenario

    sc = build_scenario(name)
    proto = sc.protocol.with_discretisation(Discretisation("implicit"))
    spec = spec_from_scenario(sc, dt=dt, protocol=proto, ports=PortPlan(), tlog=False)
    x = so3.quat_log(reference_for(spec), libm=True)
    d = np.array([max_pairwise_disagreement(xk) for xk in x], dtype=np.float64)
    t = np.arange(len(d), dtype=np.float64) * dt
    T = convergence_time(t, d, 20.0 * dt)
    last = d[t >= t[-1] - 1.0]
    return {"scenario": name, "plant": spec.plant, "T_s": T, "band_last_s_rad": float(np.max(last)),
            "final_rad": float(d[-1]), "bound_s": assess(sc.graph, sc.protocol, sc.x0).bound}


def preset_bandwidths() -> dict[str, tuple[list[float], list[float]]]:
    """Per preset, the rate loop's bandwidth ``K P torque_limit / J`` per axis (rad/s) with its
    own gains and with PX4's defaults."""
    from fta_hil.core.rigid import PRESETS

    out = {}
    default = RateParams()
    for name, pre in PRESETS.items():
        own = RateParams(pre.rate_params)
        rows = []
        for rp in (own, default):
            rows.append([rp.get(f"MC_{a}RATE_K") * rp.get(f"MC_{a}RATE_P") * pre.torque_limit[i]
                         / pre.inertia[i] for i, a in enumerate(("ROLL", "PITCH", "YAW"))])
        out[name] = (rows[0], rows[1])
    return out


def plant_step(plant: Plant, w: tuple[float, float, float]) -> Callable[[], None]:
    """``plant.step(0.01, w)`` as a callable for ``timeit``."""
    def one() -> None:
        plant.step(0.01, w)

    return one


def _step_cost(quick: bool) -> dict[str, float]:
    """One 10 ms step's cost: the kinematic plant, the rigid quadrotor (400 Hz: 4 sub-steps), in
    microseconds and in reference-loop iterations measured beside them."""
    m = rigid_model("quadrotor", None, 0.0, {}, 0.01)
    kin = Plant((0.1, 0.2, 0.3))
    rig = RigidPlant((0.1, 0.2, 0.3), m.inertia, m.torque_limit, m.substeps,
                     RateParams(m.rate_params))
    w = (0.3, -0.2, 0.1)
    n, reps = (2000, 3) if quick else (20000, 5)
    ref = reference_loop(1 if quick else 3)
    out: dict[str, float] = {}
    plants: tuple[tuple[str, Plant], ...] = (("kinematic", kin), ("rigid", rig))
    for key, plant in plants:
        best = min(timeit.repeat(plant_step(plant, w), number=n, repeat=reps)) / n
        out[f"{key}_us"] = best * 1e6
        out[f"{key}_ref_iterations"] = in_reference_iterations(best, ref)
    out["rigid_over_kinematic"] = out["rigid_us"] / out["kinematic_us"]
    out["reference_ns_per_iteration"] = ref["ns_per_iteration"]
    return out


def recording_cost(quick: bool) -> dict[str, float]:
    """A lockstep worker's whole run (``paper-global``'s 3 kinematic agents over the in-process
    loopback mesh, MAVLink over loopback UDP, no .tlog) without the bodies' rates recorded (a
    kinematic run without a sensor: :func:`fta_hil.fleet.workers.records_rates`) and with them
    recorded (its ``rates`` array set, as a rigid or sensed run's is), alternated, best of 3
    (1 quick): ticks per second side by side; and whether the recorded rates are the commands a
    tick on, as that plant's are."""
    from bridge.mesh.loopback import LoopbackBus, LoopbackHub
    from fta_hil.fleet.spec import PortPlan, spec_from_scenario
    from fta_hil.fleet.workers import LockstepWorker

    sc = build_scenario("paper-global")
    steps = 300 if quick else 3000
    best = {"off": math.inf, "on": math.inf}
    same = True
    for _ in range(1 if quick else 3):
        for key in best:
            spec = spec_from_scenario(sc, duration=steps * 0.01, dt=0.01, tlog=False,
                                      ports=PortPlan.free(sc.graph.n))
            bus = LoopbackBus(LoopbackHub())
            try:
                with LockstepWorker(spec, list(range(spec.n)), bus) as w:
                    if key == "on":
                        w.rates = np.zeros((spec.steps + 1, spec.n, 3))
                    w.preflight(0, wait_external=True)
                    t0 = time.perf_counter()
                    w.run()
                    best[key] = min(best[key], time.perf_counter() - t0)
                    if w.rates is not None:
                        same = same and bool(np.array_equal(w.rates[1:], w.omega))
            finally:
                bus.close()
    return {"ticks": float(steps), "ticks_per_s_off": steps / best["off"],
            "ticks_per_s_on": steps / best["on"], "on_over_off": best["off"] / best["on"],
            "rates_are_commands": float(same)}


def run_bench_plant(quick: bool = False) -> dict[str, Any]:
    """Every figure, printed as it comes; returned as a dict."""
    steps = 10_000 if quick else 100_000
    dL, dE = free_drift(1e-3, steps)
    coarse, fine = free_drift(4e-3, 5000)[0], free_drift(2e-3, 10000)[0]
    print(f"Torque-free, asymmetric J, |w| = 1.1 rad/s, {steps} sub-steps of 1 ms "
          f"(RK4 rates, 4th-order Magnus attitude):")
    print(f"  relative drift of the inertial angular momentum |L|  {dL:.2e}")
    print(f"  relative drift of the kinetic energy                 {dE:.2e}")
    print(f"  order: drift at 4 ms / at 2 ms over 20 s             {coarse / fine:.1f} "
          "(2^4 = 16: fourth order)")
    flips = [flip_time(a) for a in range(3)]
    print("Intermediate axis, J = diag(1, 2, 3), 1 rad/s with a 1e-3 rad/s wobble, 40 s:")
    for a, (lo, first) in enumerate(flips):
        when = "never reverses" if first is None else f"reverses first at {first:.2f} s"
        print(f"  spin about axis {a + 1}: lowest rate on it {lo:+.4f} rad/s, {when}")
    print(f"  (linearised growth about axis 2: sqrt(1/3) /s, ln(1e3)/sqrt(1/3) = "
          f"{math.log(1e3) * math.sqrt(3.0):.1f} s to O(1))")
    gains = (0.5, 2.0, 8.0)
    errs = stiff_loop_errors(gains)
    print("Stiffer rate loop -> the kinematic plant: max attitude difference over 2 s")
    for K, e in zip(gains, errs, strict=True):
        print(f"  MC_*RATE_K = {K:<4g}  {e:.2e} rad   (x K = {e * K:.2e})")
    scen = [scenario_figures(n) for n in ("paper-global", "paper-global-rigid")]
    print("Example 2 at 100 Hz (implicit step) through the reference, tol 20 g dt = 0.2 rad:")
    for s in scen:
        T = "not within tol" if s["T_s"] is None else f"{s['T_s']:.2f} s"
        print(f"  {s['scenario']:<19} T = {T} (bound {s['bound_s']:.3g} s), max over the last "
              f"second {s['band_last_s_rad']:.2e} rad, final {s['final_rad']:.2e} rad")
    bw = preset_bandwidths()
    print("Presets: the rate loop's bandwidth K P torque_limit / J per axis (rad/s)")
    for name, (own, px4) in bw.items():
        print(f"  {name:<11} {', '.join(f'{v:.3g}' for v in own)}   (with PX4's default gains: "
              f"{', '.join(f'{v:.3g}' for v in px4)})")
    cost = _step_cost(quick)
    print("One 10 ms plant step (pure Python unless compiled), beside the reference loop "
          f"({cost['reference_ns_per_iteration']:.1f} ns an iteration):")
    print(f"  kinematic           {cost['kinematic_us']:7.2f} us = "
          f"{cost['kinematic_ref_iterations']:6.0f} reference iterations")
    print(f"  rigid (400 Hz, 4x)  {cost['rigid_us']:7.2f} us = "
          f"{cost['rigid_ref_iterations']:6.0f} reference iterations "
          f"({cost['rigid_over_kinematic']:.1f} x kinematic)")
    rec = recording_cost(quick)
    print(f"A lockstep worker, paper-global's 3 kinematic agents, {rec['ticks']:.0f} ticks "
          f"(best of {1 if quick else 3}), the bodies' rates (trajectory.npz's rates):")
    print(f"  not recorded {rec['ticks_per_s_off']:7.0f} ticks/s, recorded "
          f"{rec['ticks_per_s_on']:7.0f} ticks/s (x {rec['on_over_off']:.3f}); recorded = the "
          f"commands a tick on: {bool(rec['rates_are_commands'])}")
    return {"bandwidths": bw, "momentum_drift": dL, "energy_drift": dE, "order_ratio": coarse / fine,
            "substeps": steps, "flips": [{"axis": a + 1, "lowest": lo, "first_reverse_s": f}
                                         for a, (lo, f) in enumerate(flips)],
            "stiff_loop": [{"K": K, "max_angle_rad": e} for K, e in zip(gains, errs, strict=True)],
            "scenarios": scen, "step_cost": cost, "recording": rec}
