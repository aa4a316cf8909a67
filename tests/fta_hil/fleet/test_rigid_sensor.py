"""The rigid plant (docs/plant.md) behind the measurement model (docs/sensors.md): a lockstep
fleet with every sensor option on equals the reference bit for bit over loopback and Zenoh; its
trajectory.npz records the bodies' own rates (``rates``), which lag the commands (``omega``)
and are the gyros' truth, so ``gyro_measured`` is what the vehicles sent; the same in real
time."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from fta_hil.core.scenarios import build_scenario
from fta_hil.core.sensing import SensorModel
from fta_hil.fleet.launch import measured_trajectory, reference_for, reference_run, run_fleet
from fta_hil.fleet.spec import FleetSpec, PortPlan, spec_from_scenario
from tests.fta_hil.fleet.test_sensor import _check_tlogs

#: attitude noise, gyro noise and bias, a 2-tick delay (seeded: counter-based draws)
SENSOR = SensorModel(att_noise=0.01, gyro_noise=0.02, gyro_bias=0.01, delay=2, seed=5)


def _spec(transport: str, duration: float) -> FleetSpec:
    sc = build_scenario("paper-global-rigid")  # the quadrotor preset behind PX4's rate loop
    return spec_from_scenario(sc, duration=duration, dt=0.01, transport=transport,
                              ports=PortPlan.free(sc.graph.n), sensor=SENSOR)


@pytest.mark.parametrize(("transport", "workers"), [("loopback", 1), ("zenoh", 2)])
def test_a_rigid_fleet_with_noise_bias_and_delay_equals_the_reference_bit_for_bit(
        transport: str, workers: int, tmp_path: Path) -> None:
    """150 ticks: the truth ``q`` and the bodies' ``rates`` equal the reference's (its rigid
    plants') bit for bit; the controllers flew the estimate (the noise-free reference is
    another trajectory); the bodies lag the commands; every ATTITUDE_QUATERNION a vehicle sent
    carries ``q_measured`` / ``gyro_measured`` of its tick, which the commands as the gyro's
    truth would not reproduce; joining the workers' files (``fta-hil join``) gives the same."""
    spec = _spec(transport, 1.5)
    assert spec.plant == "rigid" and spec.sensor_model == SENSOR
    res = run_fleet(spec, tmp_path, workers=workers)
    assert res.equal_to_reference is True and res.max_diff_to_reference == 0.0
    q_ref, rates_ref = reference_run(spec)
    z = np.load(tmp_path / "trajectory.npz")
    assert np.array_equal(z["q"], q_ref) and np.array_equal(z["rates"], rates_ref)
    assert res.rates is not None and np.array_equal(res.rates, z["rates"])
    assert z["rates"].shape == (spec.steps + 1, spec.n, 3) and not z["rates"][0].any()
    assert float(np.max(np.abs(reference_for(replace(spec, sensor={})) - res.q))) > 1e-3
    # the body lags its command: the rate loop needs ticks to reach a setpoint (a kinematic
    # body's rates are the command held, rates[k + 1] == omega[k])
    lag = np.abs(z["rates"][1:] - z["omega"])
    assert float(np.max(lag)) > 0.1 and float(np.mean(lag)) > 1e-3
    _check_tlogs(tmp_path, spec)
    # the commands held as the gyro's truth (the old replay) give other gyro reports
    shifted = np.concatenate([np.zeros((1, spec.n, 3)), z["omega"]])
    _, wm_cmd = measured_trajectory(spec.sensor_model, z["q"], shifted)
    assert float(np.max(np.abs(wm_cmd - z["gyro_measured"]))) > 0.1
    if workers > 1:  # `fta-hil join` of the workers' result files writes the same arrays
        from fta_hil.fleet.parts import join_parts

        join_parts([tmp_path / f"worker{w}.npz" for w in range(workers)], tmp_path / "joined")
        zj = np.load(tmp_path / "joined" / "trajectory.npz")
        assert sorted(zj.files) == sorted(z.files)
        assert all(np.array_equal(zj[k], z[k]) for k in z.files)


def test_a_rigid_real_time_fleet_records_its_bodies_rates_and_sends_their_gyro_reports(
        tmp_path: Path) -> None:
    """Real time (the per-agent chain of a real-time tick): 50 ticks; what each vehicle sent is
    the sensor's report on the recorded body rates, and those lag the commands."""
    spec = replace(_spec("loopback", 0.5), mode="realtime")
    res = run_fleet(spec, tmp_path)
    z = np.load(tmp_path / "trajectory.npz")
    assert res.rates is not None and np.array_equal(z["rates"], res.rates)
    assert float(np.max(np.abs(z["rates"][1:] - z["omega"]))) > 0.1
    _check_tlogs(tmp_path, spec)


def test_the_kinematic_plants_recorded_rates_are_the_commands_it_held(tmp_path: Path) -> None:
    """Kinematic plant with a measurement model (the workers record ``rates``): each tick's body
    rates are the previous tick's commands, bit for bit, at rest at tick 0; without a model
    trajectory.npz has the same ``rates``, from the commands."""
    sc = build_scenario("paper-global-noisy")
    spec = spec_from_scenario(sc, duration=0.3, dt=0.01, ports=PortPlan.free(sc.graph.n),
                              tlog=False)
    for run, s in (("noisy", spec), ("clean", replace(spec, sensor={}))):
        res = run_fleet(s, tmp_path / run)
        z = np.load(tmp_path / run / "trajectory.npz")
        assert res.equal_to_reference is True
        assert not z["rates"][0].any() and np.array_equal(z["rates"][1:], z["omega"])
        assert float(np.max(np.abs(z["omega"]))) > 0.1  # they flew
        assert np.array_equal(z["rates"], reference_run(s)[1])


def test_a_killed_real_time_process_keeps_its_bodies_rates_up_to_the_kill(
        tmp_path: Path) -> None:
    """A real-time worker writing its trajectory row by row (what the launcher reads of a
    process the fault plan SIGKILLs) writes its bodies' rates beside it; the merge takes them
    for the rows that process ran (here: a kill after tick 12, the rows after it unwritten) and
    leaves the bodies at rest after."""
    from bridge.mesh.loopback import LoopbackBus, LoopbackHub
    from fta_hil.fleet.launch import WorkerPart, merge_parts
    from fta_hil.fleet.workers import RealtimeWorker, rates_path

    spec = replace(_spec("loopback", 0.3), mode="realtime", tlog=False)
    agents = list(range(spec.n))
    traj = tmp_path / "worker0.traj.npy"
    bus = LoopbackBus(LoopbackHub())
    try:
        with RealtimeWorker(spec, agents, bus, traj_path=traj) as w:
            w.run()
            assert w.rates is not None
            rates = np.array(w.rates)
    finally:
        bus.close()
    assert rates_path(traj).name == "worker0.traj.rates.npy"
    assert np.array_equal(np.load(rates_path(traj)), rates)
    assert float(np.max(np.abs(rates[1:13]))) > 0.1  # they flew
    killed = 12
    q = np.lib.format.open_memmap(traj, mode="r+")
    q[killed + 1:] = np.nan  # the rows a killed process never wrote
    q.flush()
    del q
    _, _, merged, _, _ = merge_parts(spec, [WorkerPart(agents, tmp_path / "none.npz",
                                                       killed_traj=traj)])
    assert np.array_equal(merged[: killed + 1], rates[: killed + 1])
    assert not merged[killed + 1:].any()
