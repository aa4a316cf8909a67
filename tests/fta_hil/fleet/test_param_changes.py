"""Parameter changes during a run: recorded with time, tick, vehicle, values, sender and link;
the theorem's verdict from the initial parameters is marked valid until the first change that
alters it, and the final one comes from the parameters in force at the end.

The live test runs a lockstep fleet of three agents paced at wall-clock time (speed factor 1)
and acts on it from a pymavlink client over loopback UDP, each step on an event (a datagram
from the vehicle, the PARAM_VALUE or STATUSTEXT that answers a PARAM_SET), never a sleep.
"""

from __future__ import annotations

import socket
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav2

from fta_hil.cli.fleet import param_rows, theorem_text
from fta_hil.core.protocols import Discretisation
from fta_hil.core.scenarios import build_scenario
from fta_hil.core.theory import finite_time_bound
from fta_hil.fleet.launch import (
    FleetResult,
    param_changes,
    reference_for,
    run_fleet,
    theorem_over_run,
)
from fta_hil.fleet.spec import FleetSpec, PortPlan, spec_from_scenario

GCS_SYSID, GCS_COMPID = 246, 190  # the client's MAVLink address (a ground station's)


def _spec(duration: float, speed_factor: float = 0.0) -> FleetSpec:
    """paper-global: agent 0 on a linear (Lipschitz) law, agents 1 and 2 on sign, gain 1."""
    sc = build_scenario("paper-global")
    proto = sc.protocol.with_discretisation(Discretisation("implicit"))
    return spec_from_scenario(sc, duration=duration, dt=0.01, transport="loopback",
                              ports=PortPlan.free(sc.graph.n), protocol=proto, tlog=False,
                              speed_factor=speed_factor)


class _Client:
    """A ground station on the fleet's ground-station port: reads every vehicle's frames,
    sends PARAM_SET to one vehicle's socket (its ground-station or offboard link)."""

    def __init__(self, spec: FleetSpec) -> None:
        self.spec = spec
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", spec.ports.gcs_port))
        self.sock.settimeout(0.05)
        self.mav = mav2.MAVLink(None, srcSystem=GCS_SYSID, srcComponent=GCS_COMPID)
        self.mav.robust_parsing = True

    def wait_for(self, pred: Callable[[Any], bool], what: str, timeout: float = 20.0) -> Any:
        """The first message (from now) for which ``pred`` holds."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                data = self.sock.recv(65536)
            except TimeoutError:
                continue
            for m in self.mav.parse_buffer(data) or []:
                if pred(m):
                    return m
        raise AssertionError(f"timed out after {timeout} s waiting for {what}")

    def param_set(self, agent: int, name: str, value: float, *, link: str = "gcs") -> None:
        v = self.spec.ports.vehicle(agent)
        port = (v.gcs_local if link == "gcs" else v.offboard_local).port
        msg = self.mav.param_set_encode(agent + 1, 1, name.encode(), value,
                                        mav2.MAV_PARAM_TYPE_REAL32)
        self.sock.sendto(msg.pack(self.mav), ("127.0.0.1", port))

    def param_value(self, sysid: int, name: str, value: float, what: str) -> Any:
        return self.wait_for(lambda m: m.get_type() == "PARAM_VALUE" and m.get_srcSystem() == sysid
                             and m.param_id == name and m.param_value == value, what)

    def close(self) -> None:
        self.sock.close()


def run_with_client(spec: FleetSpec, out: Path, act: Callable[[_Client], None]) -> FleetResult:
    """``spec`` run in the background while ``act`` drives a ground station on it, from the
    moment vehicle 2 streams (the run has started); the run's result."""
    client = _Client(spec)
    try:
        with ThreadPoolExecutor(1) as ex:
            fut = ex.submit(run_fleet, spec, out)
            client.wait_for(lambda m: m.get_srcSystem() == 2, "a frame from vehicle 2")
            act(client)
            return fut.result(timeout=120)
    finally:
        client.close()


def test_a_ground_stations_param_set_mid_run_is_recorded_and_the_theorem_follows_it(
        tmp_path: Path) -> None:
    spec = _spec(duration=3.0, speed_factor=1.0)  # 300 ticks of 10 ms, 3 s of wall time
    g, x0 = spec.graph(), np.asarray(spec.x0)
    assert [p["FTA_GAIN"] for p in spec.params] == [1.0, 1.0, 1.0]

    def act(client: _Client) -> None:
        # a change the theorem does not read, on vehicle 1
        client.param_set(0, "FTA_CAPTURE_K", 16.0)
        client.param_value(1, "FTA_CAPTURE_K", 16.0, "vehicle 1's FTA_CAPTURE_K = 16")
        # the one it does: vehicle 2's gain halved
        client.param_set(1, "FTA_GAIN", 0.5)
        client.param_value(2, "FTA_GAIN", 0.5, "vehicle 2's FTA_GAIN = 0.5")
        # refused (out of [1e-6, 100]): the vehicle says why and keeps 0.5
        client.param_set(1, "FTA_GAIN", 1000.0)
        client.wait_for(lambda m: m.get_type() == "STATUSTEXT" and m.get_srcSystem() == 2
                        and "FTA_GAIN=1000 refused" in m.text, "vehicle 2's refusal")
        client.param_value(2, "FTA_GAIN", 0.5, "vehicle 2 still at FTA_GAIN = 0.5")
        # on vehicle 3's offboard link (as an offboard program would): in force one tick
        # after it is taken (its controller has stepped by then)
        client.param_set(2, "FTA_GAIN", 0.75, link="offboard")
        client.param_value(3, "FTA_GAIN", 0.75, "vehicle 3's FTA_GAIN = 0.75")

    res = run_with_client(spec, tmp_path / "run", act)
    s = res.summary
    ch = s["param_changes"]
    assert [(c["sysid"], c["agent"], c["name"], c["old"], c["new"], c["link"]) for c in ch] == [
        (1, 0, "FTA_CAPTURE_K", 20.0, 16.0, "gcs"), (2, 1, "FTA_GAIN", 1.0, 0.5, "gcs"),
        (3, 2, "FTA_GAIN", 1.0, 0.75, "offboard")]
    assert all((c["sender_sysid"], c["sender_compid"], c["network"]) == (GCS_SYSID, GCS_COMPID, 0)
               for c in ch)
    assert [c["alters_theorem"] for c in ch] == [False, True, False]
    # mid-run, in time order, each answered before the next was sent: strictly later ticks
    ticks = [c["tick"] for c in ch]
    assert 0 < ticks[0] < ticks[1] < ticks[2] < spec.steps, ticks
    gcs_tick = [c["t_s"] == pytest.approx(c["tick"] * spec.dt, abs=1e-9) for c in ch[:2]]
    assert gcs_tick == [True, True]  # taken at the start of the tick it is first in force
    assert ch[2]["t_s"] == pytest.approx((ch[2]["tick"] - 1) * spec.dt, abs=1e-9)
    assert s["param_refusals"] == [{"agent": 1, "sysid": 2, "network": 0, "refused": 1}]
    # the changes took effect at the ticks recorded: the reference that applies them there is
    # the fleet's trajectory bit for bit, the one that does not is not
    assert s["equal_to_reference"] is True and res.equal_to_reference is True
    assert not np.array_equal(reference_for(spec), res.q)
    # Theorem 1: gain 1 until the change, the changed gains (smallest 0.5) after
    b1 = finite_time_bound(g, x0, gain=1.0, n_lipschitz=1)[0]
    b05 = finite_time_bound(g, x0, gain=0.5, n_lipschitz=1)[0]
    th = s["theorem"]
    assert th["changed"] is True and th["verdicts"] == 2
    assert th["initial"]["bound"] == b1 and th["initial"]["gain"] == 1.0
    assert th["initial"]["valid_until_s"] == ch[1]["t_s"]
    assert th["initial"]["valid_until_tick"] == ch[1]["tick"]
    assert th["final"]["bound"] == b05 and th["final"]["gain"] == 0.5
    assert th["final"]["bound"] == pytest.approx(2 * b1, rel=1e-12)
    assert (th["final"]["valid_from_s"], th["final"]["valid_from_tick"]) == (ch[1]["t_s"], ch[1]["tick"])
    assert th["run_bound"] == b05 and s["theory"]["bound"] == b05
    assert th["final"]["theorem1"] is True and s["theory"]["summary"] == th["final"]["summary"]
    T = s["convergence_time"]
    assert s["within_bound"] is (T is not None and T <= b05)
    # the table says it too
    rows = dict(param_rows(s))
    assert f"T <= {b05:.4g} s" == rows["bound for the run"]
    assert f"until {ch[1]['t_s']:.4g} s, tick {ch[1]['tick']}" in rows["theorem, initial"]
    assert f"{b05:.4g} s (the parameters at the end, from {ch[1]['t_s']:.4g}" in theorem_text(s)
    lines = [v for k, v in param_rows(s) if k == "param change"]
    assert lines[1] == (f"{ch[1]['t_s']:.4g} s (tick {ch[1]['tick']}): vehicle 2 FTA_GAIN 1 -> 0.5 "
                        f"from {GCS_SYSID}/{GCS_COMPID} on gcs")
    assert lines[0].endswith("(theorem unchanged)") and rows["params refused"] == "vehicle 2: 1"


def _change(t: float, tick: int, agent: int, name: str, old: float, new: float) -> dict[str, Any]:
    return {"t_s": t, "tick": tick, "agent": agent, "sysid": agent + 1, "network": 0, "name": name,
            "old": old, "new": new, "link": "gcs", "sender_sysid": 255, "sender_compid": 190}


def test_the_run_bound_is_the_largest_of_the_parameter_sets_in_force() -> None:
    """A gain raised mid-run: the final bound is smaller than the initial one, but the run
    went at the slower rate until then: the bound for the run stays the initial one. A change
    that leaves the smallest gain alone does not end a verdict."""
    spec = _spec(duration=1.0)
    g, x0 = spec.graph(), np.asarray(spec.x0)
    spec.params[1]["FTA_GAIN"] = 0.5  # the fleet starts with gain 0.5 on vehicle 2
    changes = param_changes([
        {"param_changes": [_change(0.4, 40, 1, "FTA_GAIN", 0.5, 2.0)]},
        {"param_changes": [_change(0.2, 20, 2, "FTA_GAIN", 1.0, 3.0),  # min stays 0.5
                           _change(0.6, 60, 2, "FTA_GAIN", 3.0, 3.0)]},  # same value: 0 -> 1 min
    ])
    assert [c["t_s"] for c in changes] == [0.2, 0.4, 0.6]  # time order across workers
    th = theorem_over_run(spec, changes)
    assert [c["alters_theorem"] for c in changes] == [False, True, False]
    b05 = finite_time_bound(g, x0, gain=0.5, n_lipschitz=1)[0]
    b1 = finite_time_bound(g, x0, gain=1.0, n_lipschitz=1)[0]  # min(1, 2, 3) at the end
    assert th["initial"]["bound"] == b05 and th["final"]["bound"] == b1 and b1 < b05
    assert (th["initial"]["valid_until_s"], th["initial"]["valid_until_tick"]) == (0.4, 40)
    assert th["run_bound"] == b05
    # nothing changed: one verdict for the whole run
    th0 = theorem_over_run(spec, [])
    assert th0["changed"] is False and th0["initial"]["valid_until_s"] is None
    assert th0["final"]["valid_from_tick"] == 0 and th0["run_bound"] == b05
    # every agent switched to a Lipschitz law: Theorem 1 no longer holds, so no bound for the run
    off = [_change(0.1 * (i + 1), 10 * (i + 1), i, "FTA_LAW", 0.0, 1.0) for i in (1, 2)]
    th2 = theorem_over_run(spec, off)
    assert th2["final"]["theorem1"] is False and th2["final"]["bound"] is None
    assert th2["run_bound"] is None and th2["initial"]["valid_until_tick"] == 20
