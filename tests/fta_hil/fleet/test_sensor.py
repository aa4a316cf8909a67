"""The measurement model (docs/sensors.md): counter-based noise, the gyro's bias, the delay, a
restarted sensor, the reference and lockstep fleets bit for bit over loopback and Zenoh, what
the vehicles put on the wire, the noisy scenario's outcome, and bad input."""

from __future__ import annotations

import argparse
import json
import math
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil

from fta_hil.cli import build_parser
from fta_hil.cli.args import subparser
from fta_hil.cli.fleet import fleet_spec_from_args, load_fleet_toml, reparse
from fta_hil.core import so3
from fta_hil.core.metrics import max_pairwise_disagreement
from fta_hil.core.scenarios import NOISY_SENSOR, build_scenario
from fta_hil.core.sensing import SensorModel, sensor_model
from fta_hil.errors import ConfigError
from fta_hil.fleet.launch import measured_trajectory, reference_for, run_fleet
from fta_hil.fleet.sensor import Sensor, gauss_pair, uniform
from fta_hil.fleet.spec import FleetSpec, PortPlan, spec_from_scenario
from fta_hil.sim.engine import SimConfig
from fta_hil.sim.run import run_scenario

Q4 = tuple[float, float, float, float]
W3 = tuple[float, float, float]


def _quat(v: np.ndarray) -> Q4:
    q = so3.quat_exp(np.asarray(v, dtype=np.float64), libm=True)
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


def _err_rotvec(q: Q4, qm: Q4) -> np.ndarray:
    """The body-frame rotation vector of ``q^-1 qm`` (rad)."""
    return so3.quat_log(so3.quat_mul(so3.quat_conj(q), qm), libm=True)


# -- the counter-based draws -----------------------------------------------------------------

def test_counter_based_normals_have_mean_0_std_1_and_depend_only_on_their_counter() -> None:
    """40 000 normals of one seed (4 agents x 5 000 ticks x a pair): mean within 0.02 of 0 and
    std within 0.015 of 1 (4 standard errors), 4.55 % beyond 2 sigma (within 0.5 %); agents
    and the pair's two halves uncorrelated (|r| < 0.06, 4 standard errors); the same counter
    gives the same bits, another seed others."""
    g = np.array([gauss_pair(7, a, k, 0) for a in range(4) for k in range(5000)])
    z = g.ravel()
    assert abs(float(z.mean())) < 0.02 and abs(float(z.std()) - 1.0) < 0.015
    assert 0.0405 < float(np.mean(np.abs(z) > 2.0)) < 0.0505
    r = np.corrcoef(np.concatenate([g[:, 0].reshape(4, 5000), g[:, 1].reshape(4, 5000)]))
    assert float(np.max(np.abs(r - np.eye(8)))) < 0.06
    assert gauss_pair(7, 2, 123, 1) == gauss_pair(7, 2, 123, 1)
    assert gauss_pair(8, 2, 123, 1) != gauss_pair(7, 2, 123, 1)
    u = [uniform(0, 0, k, 0) for k in range(-500, 500)]  # ticks before the run too
    assert all(0.0 < x <= 1.0 for x in u) and abs(float(np.mean(u)) - 0.5) < 0.03


def test_the_gyro_bias_is_constant_per_agent_with_the_given_spread() -> None:
    """Bias only, body at rest: every reported rate of an agent is its bias, exactly, at every
    tick; over 2 000 agents the biases' per-axis std is ``gyro_bias`` within 5 %, mean ~ 0."""
    q0 = _quat(np.array([0.3, -0.2, 0.1]))
    s = Sensor(5, 0.0, 0.0, 0.02, 0, 11, q0)
    for k in range(1, 200):
        s.sample(k, q0, (0.0, 0.0, 0.0))
        assert s.body_rates() == s.bias and s.attitude() == q0
    b = np.array([Sensor(i, 0.0, 0.0, 0.02, 0, 11, q0).bias for i in range(2000)])
    assert np.all(np.abs(b.std(axis=0) / 0.02 - 1.0) < 0.05)
    assert np.all(np.abs(b.mean(axis=0)) < 0.002)


def test_gyro_noise_is_white_with_the_given_std_on_top_of_the_truth() -> None:
    w = (0.4, -0.1, 0.25)
    s = Sensor(1, 0.0, 0.01, 0.0, 0, 3, (1.0, 0.0, 0.0, 0.0))
    e = []
    for k in range(1, 4001):
        s.sample(k, (1.0, 0.0, 0.0, 0.0), w)
        e.append(np.subtract(s.body_rates(), w))
    err = np.array(e)
    assert np.all(np.abs(err.std(axis=0) / 0.01 - 1.0) < 0.05)
    assert np.all(np.abs(err.mean(axis=0)) < 0.001)
    lag1 = np.corrcoef(err[:-1, 0], err[1:, 0])[0, 1]
    assert abs(lag1) < 0.05  # white: tick to tick uncorrelated


def test_the_attitude_error_is_a_rotation_of_the_expected_size() -> None:
    """``q_meas = q ⊗ exp(δ)``: a unit quaternion whose body-frame error ``log(q^-1 q_meas)``
    has per-axis std ``att_noise`` (within 5 %), mean 0, and a mean angle of a Maxwell
    distribution's, ``2 σ sqrt(2/pi)``, within 3 %."""
    sigma = 0.02
    s = Sensor(0, sigma, 0.0, 0.0, 0, 42, (1.0, 0.0, 0.0, 0.0))
    rng = np.random.default_rng(1)
    errs = []
    for k in range(1, 3001):
        q = _quat(rng.uniform(-1.0, 1.0, 3))
        s.sample(k, q, (0.0, 0.0, 0.0))
        qm = s.attitude()
        assert abs(math.fsum(c * c for c in qm) - 1.0) < 1e-15
        errs.append(_err_rotvec(q, qm))
    e = np.array(errs)
    assert np.all(np.abs(e.std(axis=0) / sigma - 1.0) < 0.05)
    assert np.all(np.abs(e.mean(axis=0)) < 0.002)
    mean_angle = float(np.mean(np.linalg.norm(e, axis=1)))
    assert mean_angle == pytest.approx(2.0 * sigma * math.sqrt(2.0 / math.pi), rel=0.03)


# -- the delay and a restart ----------------------------------------------------------------

def test_the_delay_reports_the_truth_of_tick_k_minus_d_exactly() -> None:
    """Noise off, delay 4: tick k reports the truth of tick k - 4 bit for bit (attitude and
    rates), and before tick 4 the initial state (at rest)."""
    d = 4
    rng = np.random.default_rng(2)
    qs = [_quat(rng.uniform(-1.0, 1.0, 3)) for _ in range(40)]
    ws: list[W3] = [(0.0, 0.0, 0.0)] + [tuple(rng.uniform(-1, 1, 3).tolist()) for _ in range(39)]  # type: ignore[misc]
    s = Sensor(3, 0.0, 0.0, 0.0, d, 0, qs[0])
    assert s.attitude() == qs[0] and s.body_rates() == (0.0, 0.0, 0.0)
    for k in range(1, 40):
        s.sample(k, qs[k], ws[k])
        j = max(0, k - d)
        assert s.attitude() == qs[j] and s.body_rates() == ws[j], k


def test_a_sensor_primed_where_its_body_rested_reports_what_it_would_have_never_killed() -> None:
    """Agent 2 moves until tick 30, then rests (killed: its body keeps its attitude); a new
    sensor primed at tick 40 there reports, from tick 40 on, the very bits of the sensor that
    ran all along (every option on: the noise is counter-based)."""
    rng = np.random.default_rng(3)
    qs = [_quat(rng.uniform(-1.0, 1.0, 3)) for _ in range(31)]
    opts = (2, 0.01, 0.005, 0.002, 5, 9)
    a = Sensor(*opts, qs[0])
    truth = qs + [qs[30]] * 40
    for k in range(1, 70):
        a.sample(k, truth[k], (0.0, 0.0, 0.0) if k > 30 else (0.1, 0.2, 0.3))
        if k == 40:
            b = Sensor(*opts, truth[40], (0.0, 0.0, 0.0), 40)
        if k >= 40:
            if k > 40:
                b.sample(k, truth[k], (0.0, 0.0, 0.0))
            assert (b.attitude(), b.body_rates()) == (a.attitude(), a.body_rates()), k


# -- fleets equal the reference, and the wire carries the estimate ---------------------------

def _noisy_spec(transport: str, duration: float = 2.0) -> FleetSpec:
    sc = build_scenario("paper-global-noisy")
    return spec_from_scenario(sc, duration=duration, dt=0.01, transport=transport,
                              ports=PortPlan.free(sc.graph.n))


@pytest.mark.parametrize(("transport", "workers"), [("loopback", 1), ("zenoh", 2)])
def test_lockstep_fleet_with_noise_and_delay_equals_the_reference_bit_for_bit(
        transport: str, workers: int, tmp_path: Path) -> None:
    """Every option on (attitude noise, gyro noise and bias, a 3-tick delay): the fleet's truth
    equals the reference's bit for bit, and differs from the noise-free reference's (the
    controllers did fly the estimate); trajectory.npz keeps the truth as ``q`` and the
    estimates next to it."""
    spec = _noisy_spec(transport)
    res = run_fleet(spec, tmp_path, workers=workers)
    assert res.equal_to_reference is True and res.max_diff_to_reference == 0.0
    clean = reference_for(replace(spec, sensor={}))
    assert float(np.max(np.abs(clean - res.q))) > 1e-3
    z = np.load(tmp_path / "trajectory.npz")
    assert np.array_equal(z["q"], res.q)
    assert res.rates is not None and np.array_equal(z["rates"], res.rates)
    qm, wm = measured_trajectory(spec.sensor_model, res.q, res.rates)
    assert np.array_equal(z["q_measured"], qm) and np.array_equal(z["gyro_measured"], wm)
    sn = res.summary["sensor"]
    assert sn["delay"] == 3 and sn["delay_s"] == pytest.approx(0.03)
    assert 0.005 < sn["estimate_error_mean_rad"] < sn["estimate_error_max_rad"] < 0.2


def _check_tlogs(run: Path, spec: FleetSpec) -> None:
    """Every ATTITUDE_QUATERNION a vehicle sent (its .tlog) stamped tick k carries
    ``q_measured[k]`` and ``gyro_measured[k]`` (as float32), every ATTITUDE the estimate's Euler
    angles (a vehicle's own frames: system id ``i + 1``)."""
    from bridge.mavlink.vehicle import euler_zyx

    z = np.load(run / "trajectory.npz")
    qm, wm = z["q_measured"], z["gyro_measured"]
    f32 = np.float32
    for i in range(spec.n):
        log = mavutil.mavlink_connection(str(run / "tlog" / f"agent{i + 1}.tlog"))
        n_aq = n_att = 0
        while (m := log.recv_match(type=["ATTITUDE_QUATERNION", "ATTITUDE"])) is not None:
            if m.get_srcSystem() != i + 1:
                continue  # a neighbour's state relayed to an external controller (docs/hil.md)
            k = round(m.time_boot_ms / (spec.dt * 1000.0))
            if m.get_type() == "ATTITUDE_QUATERNION":
                sent = np.array([m.q1, m.q2, m.q3, m.q4, m.rollspeed, m.pitchspeed, m.yawspeed])
                want = np.concatenate([qm[k, i], wm[k, i]]).astype(f32)
                assert np.array_equal(sent.astype(f32), want), (i, k)
                n_aq += 1
            else:
                rpy = np.array(euler_zyx(*qm[k, i]), dtype=f32)
                assert np.array_equal(np.array([m.roll, m.pitch, m.yaw], dtype=f32), rpy)
                n_att += 1
        log.close()
        assert n_aq >= spec.steps * (0.9 if spec.mode == "realtime" else 1) and n_att > 0


def test_the_vehicles_send_the_estimate_not_the_truth(tmp_path: Path) -> None:
    """Lockstep: what each vehicle sent is the estimate of its tick, not the truth."""
    spec = _noisy_spec("loopback", duration=0.5)
    res = run_fleet(spec, tmp_path)
    _check_tlogs(tmp_path, spec)
    assert not np.array_equal(np.load(tmp_path / "trajectory.npz")["q_measured"][3:], res.q[3:])


def test_a_realtime_fleet_flies_and_sends_the_estimates(tmp_path: Path) -> None:
    """Real time (its own per-agent chain): each sample a vehicle sent, stamped with the tick
    its plant reached, carries that tick's estimate."""
    spec = replace(_noisy_spec("loopback", duration=0.5), mode="realtime")
    res = run_fleet(spec, tmp_path)
    assert res.summary["sensor"]["delay"] == 3
    _check_tlogs(tmp_path, spec)


def test_an_external_controller_flies_the_estimate_and_equals_the_reference(
        tmp_path: Path) -> None:
    """Agent 1's controller is the example program (docs/hil.md): its vehicle sends it the
    estimate, its x_i for the mesh comes from that estimate, and the lockstep fleet still
    equals the reference bit for bit."""
    import subprocess
    import sys

    from tests.helpers import ROOT, reaped

    spec = replace(_noisy_spec("loopback", duration=0.3), external=[1])
    spec_file = tmp_path / "hil.json"
    spec_file.write_text(spec.to_json())
    proc = subprocess.Popen([sys.executable, str(ROOT / "examples" / "firmware_over_mavlink.py"),
                             "--spec", str(spec_file), "--agent", "1", "--idle-exit", "20"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT,
                            start_new_session=True)
    with reaped(proc):
        res = run_fleet(spec, tmp_path / "run")
        out = proc.communicate(timeout=60)[0]
    assert proc.returncode == 0 and f"agent 1: answered {spec.steps} samples" in out, out
    assert res.equal_to_reference is True and res.max_diff_to_reference == 0.0
    assert not np.array_equal(reference_for(replace(spec, sensor={})), res.q)
    _check_tlogs(tmp_path / "run", spec)


# -- the named scenario ---------------------------------------------------------------------

def _band(q: np.ndarray, last: int) -> float:
    """The largest pairwise disagreement over the last ``last`` ticks (rad, of the truth)."""
    x = so3.quat_log(q, libm=True)
    return max(max_pairwise_disagreement(xk) for xk in x[-last:])


def test_paper_global_noisy_converges_to_a_wider_band_and_simulate_refuses_it() -> None:
    """paper-global-noisy at the fleet's 100 Hz for its 8 s (the reference, which a lockstep
    fleet equals bit for bit): consensus still comes, from 2.96 rad to under 0.1 rad within
    2 s, as without the model; over the last 2 s the sign laws chatter in a band of 0.076 rad,
    7.4 times the noise-free run's 0.0102 rad (docs/sensors.md); the delay alone makes most of
    it (0.051 rad). The vectorised simulator refuses the scenario, saying where it runs."""
    sc = build_scenario("paper-global-noisy")
    assert sc.sensor == NOISY_SENSOR and sc.expect == "noisy-band"
    spec = spec_from_scenario(sc, dt=0.01)
    assert spec.steps == 800 and spec.sensor_model == NOISY_SENSOR
    noisy = reference_for(spec)
    clean = reference_for(replace(spec, sensor={}))
    late = reference_for(replace(spec, sensor=SensorModel(delay=3).to_dict()))
    x = so3.quat_log(noisy, libm=True)
    dis = np.array([max_pairwise_disagreement(xk) for xk in x])
    assert dis[0] > 2.9 and float(np.max(dis[200:])) < 0.1
    b_noisy, b_clean, b_late = _band(noisy, 200), _band(clean, 200), _band(late, 200)
    assert b_clean == pytest.approx(0.0102, abs=5e-4)
    assert b_noisy == pytest.approx(0.076, abs=0.003)
    assert 6.5 < b_noisy / b_clean < 8.5
    assert b_late == pytest.approx(0.051, abs=0.002) and b_clean < b_late < b_noisy
    with pytest.raises(ConfigError, match=r"scenario = 'paper-global-noisy'.*fta-hil fleet "
                                          r"--scenario paper-global-noisy"):
        run_scenario(sc, SimConfig(dt=sc.dt, duration=0.1))


# -- bad input ------------------------------------------------------------------------------

@pytest.mark.parametrize(("values", "needle"), [
    ({"att_noise": -0.01}, r"sensor\.att_noise = -0\.01 .*0 \.\. 0\.5 rad"),
    ({"gyro_noise": math.nan}, r"sensor\.gyro_noise = nan .*0 \.\. 100 rad/s"),
    ({"gyro_bias": "0.1"}, r"sensor\.gyro_bias = '0\.1'"),
    ({"delay": -1}, r"sensor\.delay = -1 .*ticks >= 0"),
    ({"delay": 1.5}, r"sensor\.delay = 1\.5"),
    ({"seed": -3}, r"sensor\.seed = -3 .*0 \.\. 18446744073709551615"),
    ({"noise": 0.1}, r"sensor\.noise = 0\.1 .*att_noise, gyro_noise"),
])
def test_bad_sensor_settings_are_refused_naming_the_field(values: dict[str, object],
                                                          needle: str) -> None:
    with pytest.raises(ConfigError, match=needle):
        sensor_model(values)
    d = json.loads(_noisy_spec("loopback", duration=0.1).to_json())
    d["sensor"].update(values)
    with pytest.raises(ConfigError, match=needle):  # a spec file a worker would read
        FleetSpec.from_json(json.dumps(d))


def test_a_delay_as_long_as_the_run_is_refused_and_no_model_keeps_the_spec_of_before() -> None:
    spec = _noisy_spec("loopback", duration=0.1)  # 10 ticks
    with pytest.raises(ConfigError, match=r"sensor\.delay = 10 .*0 \.\. 9 ticks"):
        replace(spec, sensor={**spec.sensor, "delay": 10})
    plain = replace(spec, sensor={})
    assert '"sensor"' not in plain.to_json()  # the JSON (and digest) of a spec without a model
    assert FleetSpec.from_json(plain.to_json()) == plain
    assert FleetSpec.from_json(spec.to_json()) == spec and spec.digest() != plain.digest()
    assert replace(spec, sensor={"att_noise": 0.0, "seed": 4}).sensor == {}  # nothing to model


def _args(*argv: str) -> argparse.Namespace:
    p = build_parser()
    return reparse(p, ["fleet", *argv], p.parse_args(["fleet", *argv]))


@pytest.mark.parametrize(("argv", "needle"), [
    (["--att-noise", "-0.1"], r"--att-noise = -0\.1 is not allowed; allowed: a standard "
                              r"deviation in 0 \.\. 0\.5 rad"),
    (["--gyro-noise", "inf"], r"--gyro-noise = inf .*0 \.\. 100 rad/s"),
    (["--gyro-bias", "200"], r"--gyro-bias = 200\.0 .*0 \.\. 100 rad/s"),
    (["--sensor-delay", "-2"], r"--sensor-delay = -2 .*ticks >= 0"),
    (["--sensor-delay", "1.5"], r"--sensor-delay = '1\.5' .*an integer number of ticks"),
    (["--sensor-seed", "-1"], r"--sensor-seed = -1 .*0 \.\. 18446744073709551615"),
])
def test_the_command_line_refuses_bad_sensor_options_by_name(
        argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:
        _args(*argv)
    assert e.value.code == 2 and re.search(needle, capsys.readouterr().err)


def test_a_delay_longer_than_the_run_is_refused_before_anything_starts() -> None:
    with pytest.raises(ConfigError, match=r"--sensor-delay = 400 .*0 \.\. 199 ticks \(less "
                                          r"than the run's 200 ticks\)"):
        fleet_spec_from_args(_args("--sensor-delay", "400", "--duration", "2"))


def test_options_and_toml_keys_set_the_model_over_the_scenarios(tmp_path: Path) -> None:
    spec, _ = fleet_spec_from_args(_args("--scenario", "paper-global-noisy", "--sensor-delay", "1"))
    assert spec.sensor == {**NOISY_SENSOR.to_dict(), "delay": 1}
    toml = tmp_path / "fleet.toml"
    toml.write_text('att_noise = 0.02\ngyro_bias = 0.001\nsensor_delay = 2\nsensor_seed = 5\n')
    spec, _ = fleet_spec_from_args(_args("--spec", str(toml)))
    assert spec.sensor == {"att_noise": 0.02, "gyro_noise": 0.0, "gyro_bias": 0.001,
                           "delay": 2, "seed": 5}
    toml.write_text("att_noise = -0.5\n")
    with pytest.raises(ConfigError, match=r"--spec key 'att_noise' = -0\.5 is not allowed; "
                                          r"allowed: a standard deviation in 0 \.\. 0\.5 rad"):
        load_fleet_toml(toml, subparser(build_parser(), "fleet"))
    plain, _ = fleet_spec_from_args(_args())
    assert plain.sensor == {}



def test_a_restarted_real_time_agent_reports_what_it_would_have_had_it_never_died(
        tmp_path: Path) -> None:
    """Agent 1 restarted at tick 40 (a real-time worker of its own, ``first_tick`` 40, from
    the attitude its body kept, as the fault plan restarts it): what its vehicle sends from
    there on is what the same sensor would have sent had the body rested at that attitude all
    along (its ring primed with the ticks 37 .. 40, each with its own tick's noise), not a
    replay of tick 0's."""
    from bridge.mesh.loopback import LoopbackBus, LoopbackHub
    from fta_hil.fleet.workers import RealtimeWorker

    spec = replace(_noisy_spec("loopback", duration=0.6), mode="realtime")
    k0 = 40
    bus = LoopbackBus(LoopbackHub())
    try:
        with RealtimeWorker(spec, [1], bus, tmp_path / "tlog", first_tick=k0) as w:
            w.run()
            assert w.rates is not None  # a measurement model: recorded
            q, rates, first = w.q[:, 0].copy(), w.rates[:, 0].copy(), w.first_tick
    finally:
        bus.close()
    q[:first] = q[first]  # the body rested where it restarts
    assert not rates[:first + 1].any()  # at rest until its first tick (recorded: 0 there)
    # measured_trajectory's column j is agent j: agent 1's in column 1
    qm, wm = measured_trajectory(spec.sensor_model, np.stack([q, q], axis=1),
                                 np.stack([rates, rates], axis=1))
    log = mavutil.mavlink_connection(str(tmp_path / "tlog" / "agent2.tlog"))
    seen = 0
    while (m := log.recv_match(type="ATTITUDE_QUATERNION")) is not None:
        k = round(m.time_boot_ms / 10.0)
        if k <= first:
            continue  # the pre-flight's samples, before the worker's tick
        sent = np.array([m.q1, m.q2, m.q3, m.q4, m.rollspeed, m.pitchspeed, m.yawspeed])
        want = np.concatenate([qm[k, 1], wm[k, 1]])
        assert np.array_equal(sent.astype(np.float32), want.astype(np.float32)), k
        seen += 1
    log.close()
    assert seen > 10
    # a sensor primed at tick 0 instead reports the start's estimate, not tick first - 3's
    m = spec.sensor_model
    q_first = (float(q[first, 0]), float(q[first, 1]), float(q[first, 2]), float(q[first, 3]))
    s0 = Sensor(1, m.att_noise, m.gyro_noise, m.gyro_bias, m.delay, m.seed, q_first)
    assert s0.attitude() != tuple(qm[first, 1])
