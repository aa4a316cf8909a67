"""The rigid plant (docs/plant.md): Euler's equations integrated as stated, the PX4-style rate
loop, its parameters over MAVLink PARAM, its limit (a stiff loop is the kinematic plant), and
the refusals of bad inertia, torque and rate-loop values."""

from __future__ import annotations

import io
import math
from collections.abc import Iterator
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mav2

from bridge.mavlink.px4_params import RATE_PARAMS, RateParams
from bridge.mavlink.vehicle import MavlinkVehicle, VehiclePorts
from bridge.net import Endpoint, free_udp_port
from firmware_model.params import PARAMS, ParamStore
from fta_hil.bench.plant import flip_time, free_drift, stiff_loop_errors
from fta_hil.core.rigid import PRESETS, check_plant, rigid_model
from fta_hil.errors import ConfigError
from fta_hil.fleet.plant import RigidPlant
from tests.bridge.mavlink.test_vehicle import Peer

Matrix3 = tuple[float, float, float, float, float, float, float, float, float]


def test_torque_free_conserves_inertial_angular_momentum_and_energy() -> None:
    # 10^5 sub-steps of 1 ms (100 s, ~16 turns): the tolerance docs/plant.md states, 1e-11
    dL, dE = free_drift(1e-3, 100_000)
    assert dL < 1e-11 and dE < 1e-11, (dL, dE)
    # fourth order: doubling the sub-step over the same 20 s multiplies the drift by ~2^4 (a
    # second-order attitude update, e.g. the Magnus term's sign wrong, gives ~2^2)
    coarse, fine = free_drift(4e-3, 5000)[0], free_drift(2e-3, 10000)[0]
    assert 10.0 < coarse / fine < 24.0, (coarse, fine)


def test_the_intermediate_axis_flips_and_the_others_do_not() -> None:
    """Dzhanibekov: a spin about the intermediate principal axis (J = 1, 2, 3) with a 1e-3 rad/s
    wobble turns over (w_y reverses), while the same wobble on the smallest or largest axis
    stays a wobble."""
    out = {axis: flip_time(axis) for axis in range(3)}
    assert out[0][0] > 0.999 and out[2][0] > 0.999, out  # stable: |w| on the axis stays ~1
    lo, t_flip = out[1]
    assert lo < -0.999 and t_flip is not None, out  # turned over entirely
    # the flip's timing: the linearised growth rate about the intermediate axis is
    # w sqrt((J2-J1)(J3-J2)/(J1 J3)) = sqrt(1/3); from 1e-3 to O(1) takes ~ln(1e3)/0.577 = 12 s
    assert 8.0 < t_flip < 20.0, t_flip


def test_a_stiff_rate_loop_converges_to_the_kinematic_plant() -> None:
    """The same commanded rates (a smooth profile held per 10 ms tick) into the kinematic plant
    and into rigid plants with ever stiffer loops (MC_*RATE_K; P only, loop bandwidth K P
    torque / J, 500 K rad/s on x): the largest attitude difference over 2 s shrinks like 1/K,
    measured 4.9e-3, 1.2e-3, 2.5e-4 rad for K = 0.5, 2, 8, i.e. below 2.5e-3 / K rad. (A
    first-order loop of bandwidth b lags a command that changes by dw a tick by dw / b.)"""
    errs = stiff_loop_errors((0.5, 2.0, 8.0))
    assert errs[0] > errs[1] > errs[2], errs
    assert all(e * K < 2.5e-3 for e, K in zip(errs, (0.5, 2.0, 8.0), strict=True)), errs
    assert 3.0 < errs[0] / errs[1] < 5.5 and 3.0 < errs[1] / errs[2] < 5.5, errs  # ~ x4 per x4


def test_the_rate_loop_is_pxs_pid_on_the_torque_limit() -> None:
    """The first sub-step after a setpoint step: torque = (K P e + FF sp) * torque limit, no
    D kick (D acts on the measured rate, not the error) and no integral yet; a steady command
    is tracked (the integrator removes the gyroscopic torque's offset); a command beyond
    what the torque can reach saturates without winding the integrator past INT_LIM. The
    impulse integral |tau| dt adds each sub-step's |tau| ds."""
    pre = PRESETS["quadrotor"]
    J: Matrix3 = (pre.inertia[0], 0.0, 0.0, 0.0, pre.inertia[1], 0.0, 0.0, 0.0, pre.inertia[2])
    rp = RateParams({"MC_ROLLRATE_FF": 0.1})
    p = RigidPlant((0.0, 0.0, 0.0), J, pre.torque_limit, 1, rp)
    p.step(0.0025, (0.5, 0.0, -0.2))  # one 400 Hz sub-step
    assert p.torque == pytest.approx(((0.15 * 0.5 + 0.1 * 0.5) * 2.8, 0.0, 0.2 * -0.2 * 0.8),
                                     rel=1e-15)
    assert p.impulse == pytest.approx(0.0025 * math.hypot(*p.torque), rel=1e-15)
    for _ in range(2400):  # 6 s (PX4's yaw gains on this torque: a ~3 rad/s loop)
        p.step(0.0025, (0.5, 0.3, -0.2))
    assert p.body_rates() == pytest.approx((0.5, 0.3, -0.2), abs=3e-3)
    assert p.omega == (0.5, 0.3, -0.2)
    before = p.impulse
    s = RigidPlant((0.0, 0.0, 0.0), J, pre.torque_limit, 4, RateParams())
    s.step(0.01, (500.0, -500.0, 500.0))  # four sub-steps, every axis saturated
    assert s.impulse == pytest.approx(0.01 * math.hypot(*pre.torque_limit), rel=1e-14)
    for _ in range(400):
        p.step(0.0025, (200.0, 0.0, 0.0))  # beyond reach in 1 s (96 rad/s^2): saturated
    assert p.torque[0] == 2.8
    assert p.impulse - before >= 400 * 0.0025 * 2.8
    assert abs(p._integral[0]) <= 0.3


@pytest.fixture
def rigid_vehicle() -> Iterator[tuple[MavlinkVehicle, Peer, RigidPlant]]:
    gcs = Peer(255, mav2.MAV_COMP_ID_MISSIONPLANNER)
    off = Peer(250, mav2.MAV_COMP_ID_ONBOARD_COMPUTER)
    ports = VehiclePorts(Endpoint("127.0.0.1", free_udp_port()), Endpoint("127.0.0.1", off.link.port),
                         Endpoint("127.0.0.1", free_udp_port()), Endpoint("127.0.0.1", gcs.link.port))
    m = rigid_model("quadrotor", None, 100.0, {}, 0.01)  # one sub-step a tick: see its torque
    rp = RateParams(m.rate_params)
    plant = RigidPlant((0.1, 0.0, 0.0), m.inertia, m.torque_limit, m.substeps, rp)
    v = MavlinkVehicle(3, ports, ParamStore(), plant, tlog=io.BytesIO(), rate_params=rp)
    try:
        yield v, gcs, plant
    finally:
        v.close()
        gcs.close()
        off.close()


def test_the_vehicle_serves_the_rate_loop_over_param_and_reports_the_bodys_rates(
        rigid_vehicle: tuple[MavlinkVehicle, Peer, RigidPlant]) -> None:
    v, gcs, plant = rigid_vehicle
    port = v.gcs.udp.port
    n = len(PARAMS) + len(RATE_PARAMS)
    gcs.send(gcs.mav.param_request_list_encode(3, 1), port)
    vals = [m for m in gcs.recv(v) if m.get_type() == "PARAM_VALUE"]
    assert [p.param_index for p in vals] == list(range(n)) and {p.param_count for p in vals} == {n}
    by = {p.param_id: p.param_value for p in vals}
    assert by["MC_ROLLRATE_P"] == pytest.approx(0.15) and by["MC_YR_INT_LIM"] == pytest.approx(0.3)
    assert by["FTA_GAIN"] == 1.0  # the firmware's rows first, unchanged
    # a running vehicle: 0.5 s of 10 ms ticks under a roll-rate command
    for k in range(50):
        plant.step(0.01, (1.0, 0.0, 0.0))
        v.service(k * 0.01)
    gcs.send(gcs.mav.param_set_encode(3, 1, b"MC_ROLLRATE_P", 0.3, mav2.MAV_PARAM_TYPE_REAL32), port)
    pv = [m for m in gcs.recv(v) if m.get_type() == "PARAM_VALUE"]
    assert (pv[0].param_id, pv[0].param_value, pv[0].param_index) == (
        "MC_ROLLRATE_P", pytest.approx(0.3), len(PARAMS))
    assert plant.params.get("MC_ROLLRATE_P") == pytest.approx(0.3)
    # the next step uses it: its roll torque with P at 0.3 (the 0.15 before would give another)
    e, integ, acc = 1.0 - plant.w[0], plant._integral[0], plant._accel[0]
    plant.step(0.01, (1.0, 0.0, 0.0))
    kp = plant.params.get("MC_ROLLRATE_P")  # 0.3 as float32 carries it
    assert plant.torque[0] == pytest.approx((kp * e + integ - 0.003 * acc) * 2.8, rel=1e-12)
    assert plant.torque[0] != pytest.approx((0.15 * e + integ - 0.003 * acc) * 2.8, rel=1e-3)
    # out of range: refused by name and range, the value kept
    gcs.send(gcs.mav.param_set_encode(3, 1, b"MC_ROLLRATE_K", 500.0, mav2.MAV_PARAM_TYPE_REAL32),
             port)
    msgs = gcs.recv(v)
    assert any(m.get_type() == "STATUSTEXT" and "MC_ROLLRATE_K=500 refused: [0.01,100]" in m.text
               for m in msgs)
    assert plant.params.get("MC_ROLLRATE_K") == 1.0
    # ATTITUDE carries the body's own rates, not the setpoint
    gcs.send(gcs.mav.command_long_encode(3, 1, mav2.MAV_CMD_REQUEST_MESSAGE, 0,
                                         mav2.MAVLINK_MSG_ID_ATTITUDE, 0, 0, 0, 0, 0, 0), port)
    att = [m for m in gcs.recv(v) if m.get_type() == "ATTITUDE"][-1]
    assert att.rollspeed == pytest.approx(plant.w[0], rel=1e-6)
    assert abs(att.rollspeed - 1.0) > 1e-3 and plant.omega == (1.0, 0.0, 0.0)


@pytest.mark.parametrize(("kw", "match"), [
    ({"inertia": [[1, 0.5, 0], [0, 1, 0], [0, 0, 1]]}, r"inertia = .*not symmetric: J\[0\]\[1\]"),
    ({"inertia": [1.0, -2.0, 1.0]}, r"inertia = .*not positive definite"),
    ({"inertia": [1.0, 1.0, 3.0]}, r"inertia = .*J1 \+ J2 >= J3"),
    ({"inertia": "drone"}, r"inertia = 'drone'.*quadrotor \| cubesat-3u"),
    ({"inertia": [1.0, 2.0, 2.5]}, r"torque_limit = None.*custom inertia has no preset"),
    ({"torque_limit": [1.0, 0.0, 1.0]}, r"torque_limit = \[1.0, 0.0, 1.0\].*N m > 0"),
    ({"rate_loop_hz": 50.0}, r"rate_loop_hz = 50.0.*below the control rate 100 Hz"),
    ({"rate_loop_hz": 250.0}, r"rate_loop_hz = 250.0.*2.5 sub-steps.*not a whole number"),
    ({"rate_params": {"MC_ROLLRATE_Q": 1.0}}, r"rate_params = .*unknown parameter 'MC_ROLLRATE_Q'"),
    ({"rate_params": {"MC_ROLLRATE_K": 0.0}}, r"rate_params = .*MC_ROLLRATE_K = 0.0 is out of "
                                              r"range; allowed: number in \[0.01, 100.0\]"),
])
def test_bad_rigid_plant_values_are_refused_by_name(kw: dict[str, object], match: str) -> None:
    args = {"inertia": "quadrotor", "torque_limit": None, "rate_loop_hz": 0.0, "rate_params": {}}
    args.update(kw)
    with pytest.raises(ConfigError, match=match):
        check_plant("rigid", args["inertia"], args["torque_limit"], args["rate_loop_hz"],
                    args["rate_params"], 0.01)


def test_the_kinematic_plant_takes_no_rigid_option_and_the_cli_names_its_options() -> None:
    with pytest.raises(ConfigError, match=r"torque_limit = 1.0.*with plant = kinematic"):
        check_plant("kinematic", "quadrotor", 1.0, 0.0, {}, 0.01)
    with pytest.raises(ConfigError, match=r"plant = 'flexible'.*kinematic \| rigid"):
        check_plant("flexible", "quadrotor", None, 0.0, {}, 0.01)
    from fta_hil.cli import build_parser
    from fta_hil.cli.fleet import fleet_spec_from_args

    def spec_of(*argv: str):  # type: ignore[no-untyped-def]
        return fleet_spec_from_args(build_parser().parse_args(["fleet", *argv]))[0]

    with pytest.raises(ConfigError, match=r"--rate-loop-hz = 50.0 .*below the control rate"):
        spec_of("--plant", "rigid", "--rate-loop-hz", "50")
    with pytest.raises(ConfigError, match=r"--inertia = .*not positive definite"):
        spec_of("--plant", "rigid", "--inertia", "1,-1,1", "--torque-limit", "1")
    with pytest.raises(ConfigError, match=r"--rate-param = 'MC_ROLLRATE_P'.*NAME=VALUE"):
        spec_of("--plant", "rigid", "--rate-param", "MC_ROLLRATE_P")
    with pytest.raises(ConfigError, match=r"--inertia = 'cubesat-3u'.*with plant = kinematic"):
        spec_of("--inertia", "cubesat-3u")
    s = spec_of("--plant", "rigid", "--inertia", "cubesat-3u", "--rate", "10",
                "--rate-param", "MC_YAWRATE_P=5")
    m = s.rigid()
    assert m is not None and (m.preset, m.substeps, m.rate_loop_hz) == ("cubesat-3u", 10, 100.0)
    assert m.rate_params["MC_YAWRATE_P"] == 5.0 and m.rate_params["MC_ROLLRATE_P"] == 41.867
    assert m.inertia[0] == pytest.approx(4.0 * (0.1**2 + 0.34**2) / 12.0, rel=1e-15)
    assert spec_of().rigid() is None and spec_of().plant == "kinematic"


def test_a_toml_spec_takes_the_rigid_plant_in_tomls_own_types(tmp_path: Path) -> None:
    from fta_hil.cli.fleet import fleet_spec_from_file

    p = tmp_path / "fleet.toml"
    p.write_text('plant = "rigid"\n'
                 'inertia = [[0.03, 0.0, 0.0], [0.0, 0.03, 0.001], [0.0, 0.001, 0.05]]\n'
                 'torque_limit = [2.8, 1.7, 0.8]\nrate_loop_hz = 1000\n'
                 'rate_param = { MC_ROLLRATE_P = 0.2, MC_YAWRATE_I = 0.05 }\n')
    m = fleet_spec_from_file(p).rigid()
    assert m is not None and m.preset is None and (m.substeps, m.rate_loop_hz) == (10, 1000.0)
    assert m.inertia == (0.03, 0.0, 0.0, 0.0, 0.03, 0.001, 0.0, 0.001, 0.05)
    assert m.torque_limit == (2.8, 1.7, 0.8)
    assert (m.rate_params["MC_ROLLRATE_P"], m.rate_params["MC_YAWRATE_I"]) == (0.2, 0.05)
    p.write_text('plant = "rigid"\nrate_param = { MC_ROLLRATE_P = "fast" }\n')
    with pytest.raises(ConfigError, match=r"--rate-param = .MC_ROLLRATE_P=.fast.. is not allowed"):
        fleet_spec_from_file(p)
