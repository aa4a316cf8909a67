"""The Foxglove view: every run's MCAP read back with the ``mcap`` package, the live view's
WebSocket spoken by a client of Foxglove's protocol, bad input refused before a fleet starts.

Real components: launched fleets (worker processes over loopback UDP), the ``fta-hil view``
process the launcher starts, the SDK's WebSocket server, a ``websockets`` client.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import json
import math
import socket
import struct
import threading
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from fta_hil.core import so3
from fta_hil.core.metrics import lyapunov_v, max_pairwise_disagreement
from fta_hil.core.protocols import Discretisation
from fta_hil.core.scenarios import build_scenario
from fta_hil.errors import ConfigError
from fta_hil.fleet.launch import FleetResult, run_fleet
from fta_hil.fleet.spec import FleetSpec, PortPlan, spec_from_scenario
from fta_hil.view.channels import JSON_SCHEMAS, STATIC_PERIOD_S, TOPICS
from fta_hil.view.plan import ViewPlan
from fta_hil.view.replay import decimated
from tests.helpers import free_tcp_port

#: the protocol the SDK's server speaks (0.30: ``foxglove.sdk.v1``; the same messages as the
#: older ``foxglove.websocket.v1``: serverInfo, advertise, subscribe, binary message data)
SUBPROTOCOL = "foxglove.sdk.v1"


def _spec(duration: float, speed_factor: float = 0.0) -> FleetSpec:
    sc = build_scenario("paper-global")  # the paper's Example 2: 3 agents on a line
    proto = sc.protocol.with_discretisation(Discretisation("implicit"))
    return spec_from_scenario(sc, duration=duration, dt=0.01, ports=PortPlan.free(sc.graph.n),
                              protocol=proto, tlog=False, speed_factor=speed_factor)


def _read(path: Path) -> tuple[dict[str, tuple[str, str]], dict[str, list[tuple[int, Any]]]]:
    """(topic -> (encoding, schema name)) and (topic -> [(log time ns, decoded message)]):
    protobuf decoded through the file's own schemas, JSON parsed."""
    topics: dict[str, tuple[str, str]] = {}
    msgs: dict[str, list[tuple[int, Any]]] = {}
    protobuf = DecoderFactory()
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        for ch in summary.channels.values():
            topics[ch.topic] = (ch.message_encoding, summary.schemas[ch.schema_id].name)
        for schema, ch, m in reader.iter_messages(log_time_order=True):
            if ch.message_encoding == "json":
                dec: Any = json.loads(m.data)
            else:
                decode = protobuf.decoder_for(ch.message_encoding, schema)
                assert decode is not None
                dec = decode(m.data)
            msgs.setdefault(ch.topic, []).append((m.log_time, dec))
        for cid, count in summary.statistics.channel_message_counts.items():
            assert count == len(msgs.get(summary.channels[cid].topic, []))
    return topics, msgs


def _check_channels(topics: dict[str, tuple[str, str]]) -> None:
    assert topics == {t: ("json" if s in JSON_SCHEMAS else "protobuf", s)
                      for t, s in TOPICS.items()}


def _tick(sec: int, nanos: int, dt: float) -> int:
    k = (sec + nanos * 1e-9) / dt
    assert abs(k - round(k)) < 1e-6  # samples are stamped k h exactly
    return round(k)


def test_every_run_writes_run_mcap_equal_to_its_trajectory(tmp_path: Path) -> None:
    """The default run: run.mcap beside trajectory.npz, written after the run at 30 Hz from the
    trajectory: each channel with its schema, one frame per decimated tick, quaternions and
    rate commands equal to trajectory.npz there (exactly: protobuf doubles), the metrics those
    of the frame, the verdict and the scene once a simulated second."""
    spec = _spec(duration=1.0)
    res = run_fleet(spec, tmp_path)
    assert res.equal_to_reference is True
    z = np.load(tmp_path / "trajectory.npz")
    q, omega = z["q"], z["omega"]
    path = tmp_path / "run.mcap"
    assert res.summary["view"]["mcap"] == str(path) and not res.summary["view"]["live"]
    topics, msgs = _read(path)
    _check_channels(topics)
    ticks = decimated(z["t"], 30.0)  # the first tick at or after each 1/30 s, and the last
    assert list(ticks[:5]) == [0, 4, 7, 10, 14] and ticks[-1] == spec.steps == 100
    assert len(ticks) == 31
    frames = msgs["/fleet/transforms"]
    assert len(frames) == len(msgs["/fleet/metrics"]) == len(msgs["/fleet/rates"]) == len(ticks)
    statics = math.floor(spec.steps * spec.dt / STATIC_PERIOD_S) + 1  # t = 0 and 1 s
    assert len(msgs["/fleet/scene"]) == len(msgs["/fleet/theorem"]) == statics == 2
    g = spec.graph()
    for k, (log_ns, tf), (_, met), (_, rates) in zip(ticks, frames, msgs["/fleet/metrics"],
                                                      msgs["/fleet/rates"], strict=True):
        assert log_ns == round(k * spec.dt * 1e9)
        assert [t.child_frame_id for t in tf.transforms] == ["agent_0", "agent_1", "agent_2"]
        for i, t in enumerate(tf.transforms):
            assert t.parent_frame_id == "world"
            assert _tick(t.timestamp.seconds, t.timestamp.nanos, spec.dt) == k
            r = t.rotation
            assert [r.w, r.x, r.y, r.z] == list(q[k, i])
        want = omega[k - 1] if k > 0 else np.zeros((3, 3))
        assert [[a["x"], a["y"], a["z"]] for a in rates["agents"]] == want.tolist()
        x = so3.quat_log(q[k], libm=True)
        assert met["disagreement"] == max_pairwise_disagreement(x)
        assert met["V"] == lyapunov_v(g, x)
        assert met["band"] == res.summary["tol"]
    theorem = msgs["/fleet/theorem"][0][1]
    assert theorem["bound_s"] == res.summary["theory"]["bound"] and theorem["theorem1"] is True
    assert theorem["edges"] == [[0, 1], [1, 2]]
    # the guaranteed line starts at V(0) and falls at Theorem 1's rate, V0 / bound
    assert msgs["/fleet/metrics"][0][1]["V_guaranteed"] == pytest.approx(theorem["V0"])
    assert theorem["rate"] == pytest.approx(theorem["V0"] / theorem["bound_s"])
    scene = msgs["/fleet/scene"][0][1]
    edges = next(e for e in scene.entities if e.id == "edges")
    assert edges.frame_id == "world" and len(edges.lines[0].points) == 2 * 2
    axes = [e for e in scene.entities if e.id.startswith("agent_")]
    assert [e.frame_id for e in axes] == ["agent_0", "agent_1", "agent_2"]
    assert all(len(e.arrows) == 3 for e in axes)
    # the bodies do not overlap: every pair farther apart than two axis lengths
    pos = np.array([[t.translation.x, t.translation.y, t.translation.z]
                    for t in frames[0][1].transforms])
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    assert d[np.triu_indices(3, 1)].min() > 2.0


def test_no_mcap_writes_none(tmp_path: Path) -> None:
    res = run_fleet(_spec(duration=0.05), tmp_path, view=ViewPlan(record=False))
    assert res.summary["view"] is None and not (tmp_path / "run.mcap").exists()


async def _watch(url: str, done: threading.Event) -> dict[str, int]:
    """Subscribe to every channel the server advertises; once each has delivered a message,
    close the connection (while the fleet runs). Returns the messages received per topic."""
    import websockets

    got: dict[str, int] = {}
    async with websockets.connect(url, subprotocols=[SUBPROTOCOL]) as ws:  # type: ignore[list-item]
        assert ws.subprotocol == SUBPROTOCOL
        channels: dict[int, str] = {}
        while len(channels) < len(TOPICS):
            msg = json.loads(await ws.recv())
            if msg["op"] == "advertise":
                channels.update({c["id"]: c["topic"] for c in msg["channels"]})
                assert {c["topic"]: c["schemaName"] for c in msg["channels"]}.items() <= \
                    TOPICS.items()
        subs = dict(enumerate(channels))
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": sid, "channelId": cid} for sid, cid in subs.items()]}))
        while len(got) < len(TOPICS):
            data = await ws.recv()
            if isinstance(data, bytes) and data[0] == 1:  # message data: op, sub id, log time
                _, sid, _ = struct.unpack_from("<BIQ", data)
                topic = channels[subs[sid]]
                got[topic] = got.get(topic, 0) + 1
        assert not done.is_set()  # the fleet still runs as the viewer leaves
    return got


def test_live_view_serves_every_channel_and_a_viewer_leaving_changes_nothing(
        tmp_path: Path) -> None:
    """``--live``: a client of Foxglove's protocol subscribes to the view's server while the
    fleet runs (paced at real time), receives each channel, and disconnects mid-run; the run
    still equals the reference bit for bit, and the MCAP the view recorded from the wire holds
    every vehicle's quaternions equal to trajectory.npz at their ticks, to float32."""
    spec = _spec(duration=1.5, speed_factor=1.0)
    # normal scheduling: on a CI host whose cores other tests keep busy, an idle-class view
    # could be starved past the end of this short run
    plan = ViewPlan(live=True, port=free_tcp_port(), sched="normal")
    started, done = threading.Event(), threading.Event()
    out: dict[str, Any] = {}

    def fleet() -> None:
        try:
            out["res"] = run_fleet(spec, tmp_path, view=plan, on_start=lambda _: started.set())
        except BaseException as e:  # re-raised below
            out["err"] = e
        finally:
            done.set()
            started.set()

    th = threading.Thread(target=fleet)
    th.start()
    try:
        assert started.wait(60)
        assert "err" not in out, out.get("err")
        got = asyncio.run(asyncio.wait_for(_watch(f"ws://127.0.0.1:{plan.port}", done), 30))
    finally:
        th.join(120)
    assert "err" not in out, out.get("err")
    res: FleetResult = out["res"]
    assert set(got) == set(TOPICS)
    assert res.equal_to_reference is True
    view = res.summary["view"]
    assert view["live"] and view["url"] == f"ws://127.0.0.1:{plan.port}" and "error" not in view
    assert view["vehicles"] == 3 and view["requests_acked"] == view["requests_sent"] == 9
    z = np.load(tmp_path / "trajectory.npz")
    q32, om32 = z["q"].astype(np.float32), z["omega"].astype(np.float32)
    topics, msgs = _read(tmp_path / "run.mcap")
    _check_channels(topics)
    assert {t: len(m) for t, m in msgs.items()} == view["counts"]
    seen = np.zeros((spec.steps + 1, spec.n), dtype=bool)
    for _, tf in msgs["/fleet/transforms"]:
        for t in tf.transforms:
            i = int(t.child_frame_id.removeprefix("agent_"))
            k = _tick(t.timestamp.seconds, t.timestamp.nanos, spec.dt)
            r = t.rotation
            assert np.array_equal(np.array([r.w, r.x, r.y, r.z], dtype=np.float32), q32[k, i])
            seen[k, i] = True
    for _, rates in msgs["/fleet/rates"]:
        for a in rates["agents"]:
            k = round(a["t_s"] / spec.dt)
            want = om32[k - 1, a["agent"]] if k > 0 else np.zeros(3, dtype=np.float32)
            assert np.array_equal(np.array([a["x"], a["y"], a["z"]], dtype=np.float32), want)
    # samples of every vehicle to the end of the run (the view kept recording after the viewer
    # left): ~30 a second, never fewer than the default stream's 10 (a loaded host can delay
    # the requests; a frame shows the newest sample of each, so one may pass between frames)
    per_agent = seen.sum(axis=0)
    assert per_agent.min() >= 10 * spec.steps * spec.dt
    assert seen[-5:].any(axis=0).all()
    # the last frame's metrics are those of the last attitudes heard (float32 from the wire)
    last = msgs["/fleet/metrics"][-1][1]
    qs = np.array([[t.rotation.w, t.rotation.x, t.rotation.y, t.rotation.z]
                   for t in msgs["/fleet/transforms"][-1][1].transforms])
    x = so3.quat_log(qs, libm=True)
    assert last["agents_heard"] == 3 and last["disagreement"] == max_pairwise_disagreement(x)
    assert last["V"] == lyapunov_v(spec.graph(), x) and last["band"] == res.summary["tol"]


def _refused(tmp_path: Path, argv: list[str]) -> str:
    """``fta-hil fleet ARGV`` in this process: exit 2 and the error line (nothing started)."""
    from fta_hil.cli import main

    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        rc = main(["fleet", "--out", str(tmp_path / "out"), "--no-plots", *argv])
    assert rc == 2
    assert not (tmp_path / "out" / "worker0.log").exists()  # refused before any worker
    return err.getvalue()


def test_bad_input_is_refused_before_the_fleet_starts(tmp_path: Path) -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        msg = _refused(tmp_path, ["--live", "--live-port", str(port)])
        assert f"--live-port = {port} is not allowed" in msg and "in use on 127.0.0.1" in msg
        with pytest.raises(ConfigError, match=r"^--live-port = "):
            run_fleet(_spec(0.05), tmp_path / "api", view=ViewPlan(live=True, port=port))
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    msg = _refused(tmp_path, ["--mcap", str(blocker / "run.mcap")])
    assert f"--mcap = '{blocker / 'run.mcap'}' is not allowed; allowed: a writable file" in msg
    msg = _refused(tmp_path, ["--mcap", str(tmp_path)])
    assert "it is a folder" in msg
    assert "--no-mcap = True is not allowed" in _refused(tmp_path, ["--no-mcap", "--mcap", "x"])
    assert "--live-forward = 14560 is not allowed; allowed: with --live" in _refused(
        tmp_path, ["--live-forward", "14560"])
    assert ("--live-forward = 14550 is not allowed; allowed: a port in 1024 .. 65535 whose 1 "
            "port(s) miss the ground-station port(s) 14550 .. 14550") in _refused(
        tmp_path, ["--live", "--live-port", "0", "--live-forward", "14550"])
    assert "--view-rate = 5000.0 is not allowed; allowed: a rate in (0, 1000] Hz" in _refused(
        tmp_path, ["--view-rate", "5000"])
    spec = _spec(0.05)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as gcs:  # a ground station holds it
        gcs.bind(("127.0.0.1", spec.ports.gcs_port))
        with pytest.raises(ConfigError, match=rf"^--gcs-port = {spec.ports.gcs_port} is not "
                           "allowed; allowed: a UDP port free on 127.0.0.1 for the live view"):
            run_fleet(spec, tmp_path / "gcs", view=ViewPlan(live=True, port=0))
    with pytest.raises(ConfigError, match=r"^--live = True is not allowed; allowed: with --gcs udp"):
        run_fleet(replace(spec, ports=replace(spec.ports, gcs_host="192.0.2.1")),
                  tmp_path / "far", view=ViewPlan(live=True, port=0))
    assert not any((tmp_path / d / "worker0.log").exists() for d in ("api", "gcs", "far"))


def test_the_view_command_refuses_bad_input_before_it_listens(tmp_path: Path) -> None:
    from fta_hil.cli import main

    def refused(*argv: str) -> str:
        err = io.StringIO()
        with contextlib.redirect_stderr(err):
            assert main(["view", *argv]) == 2
        return err.getvalue()

    assert "--spec/--agents = None is not allowed; allowed: a fleet spec" in refused()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as gcs:
        gcs.bind(("127.0.0.1", 0))
        port = gcs.getsockname()[1]
        assert f"--gcs-port = {port} is not allowed; allowed: a UDP port free" in refused(
            "--agents", "3", "--gcs-port", str(port), "--no-server")
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        assert f"--port = {port} is not allowed" in refused("--agents", "3", "--port", str(port))
    assert "--mcap = " in refused("--agents", "3", "--no-server", "--mcap", str(tmp_path))
    assert ("--forward = 14550 is not allowed; allowed: a port in 1024 .. 65535 whose 1 port(s) "
            "miss the ground-station port(s) 14550 .. 14550") in refused(
        "--agents", "3", "--gcs-port", "14550", "--no-server", "--forward", "14550")
    for host, why in (("224.0.0.1", "a multicast address"), ("255.255.255.255", "broadcast"),
                      ("example.com", "host names are not looked up")):
        msg = refused("--agents", "3", "--no-server", "--listen", host)
        assert f"--listen = {host!r} is not allowed; allowed: a unicast" in msg and why in msg


def test_the_view_binds_the_address_it_is_given() -> None:
    """Loopback unless told: another host's fleet is heard on the address the user names (checked
    here without a socket on it), IPv6 literals on an IPv6 socket."""
    from fta_hil.view.live import bind_addresses

    assert bind_addresses("127.0.0.1", [14550]) == [(socket.AF_INET, ("127.0.0.1", 14550))]
    assert bind_addresses("192.0.2.7", [14550, 14551]) == [
        (socket.AF_INET, ("192.0.2.7", 14550)), (socket.AF_INET, ("192.0.2.7", 14551))]
    assert bind_addresses("2001:db8::7", [14550]) == [(socket.AF_INET6, ("2001:db8::7", 14550))]


def test_the_layout_shows_every_channel() -> None:
    """docs/foxglove-layout.json: every panel is placed, and every path it plots names a
    channel of the view and a field of that channel's schema; between them the panels show
    every channel (the 3D panel the transforms, in world, and the scene)."""
    import re

    from tests.helpers import ROOT

    lay = json.loads((ROOT / "docs" / "foxglove-layout.json").read_text())

    def leaves(node: Any) -> list[str]:
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(lay["layout"])) == sorted(lay["configById"])
    shown: set[str] = set()
    for pid, cfg in lay["configById"].items():
        kind = pid.split("!")[0]
        if kind == "3D":
            assert cfg["followTfFrame"] == "world"
            shown |= {"/fleet/transforms"} | {t for t, c in cfg["topics"].items() if c["visible"]}
        elif kind == "Plot":
            for p in cfg["paths"]:
                topic, _, rest = p["value"].partition(".")
                schema = JSON_SCHEMAS[TOPICS[topic]]
                fields = re.findall(r"(?:^|\.)([A-Za-z_]+)", rest)
                props = schema["properties"]
                for f in fields:  # agents[:]{agent==0}.x: agents, then x of an item
                    assert f in props, (pid, p["value"], f)
                    props = props[f].get("items", {}).get("properties", props)
                shown.add(topic)
        elif kind == "RawMessages":
            assert cfg["topicPath"] in TOPICS
            shown.add(cfg["topicPath"])
    assert shown == set(TOPICS)


def test_a_view_started_by_hand_shows_a_fleet_it_did_not_start(tmp_path: Path) -> None:
    """``fta-hil view --agents 3`` (no spec: frames only), started before a fleet it knows
    nothing of but its ground-station port and its signing key, records each vehicle's
    attitudes as they were on the wire (signed frames, checked with the key; its requests
    signed, which the vehicles take); without a graph there are no edges and no V, and the
    verdict says why."""
    import subprocess
    import sys

    from fta_hil.fleet.launch import stop_session
    from tests.helpers import ROOT, reaped

    key = tmp_path / "fleet.key"
    key.write_bytes(bytes(range(32)))
    spec = replace(_spec(duration=0.5, speed_factor=1.0),  # paced as a watched fleet: 0.5 s
                   signing_key_file=str(key))
    mcap, stats = tmp_path / "view.mcap", tmp_path / "view.json"
    cmd = [sys.executable, "-m", "fta_hil.cli", "view", "--agents", "3", "--gcs-port",
           str(spec.ports.gcs_port), "--no-server", "--mcap", str(mcap), "--stats", str(stats),
           "--sched", "normal",  # not starved by a busy CI host during this short run
           "--signing-key", str(key)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            cwd=ROOT, start_new_session=True)
    with reaped(proc):
        assert proc.stdout is not None
        lines = [proc.stdout.readline()]
        while not lines[-1].startswith("recording to"):  # printed once it listens
            assert lines[-1], lines
            lines.append(proc.stdout.readline())
        assert lines[0].startswith(f"listening for 3 vehicles on udp 127.0.0.1:"
                                   f"{spec.ports.gcs_port}")
        res = run_fleet(spec, tmp_path / "fleet", view=ViewPlan(record=False))
        stop_session(proc)
        assert proc.returncode == 0
    assert res.equal_to_reference is True and res.summary["view"] is None
    figs = json.loads(stats.read_text())
    assert figs["vehicles"] == 3 and figs["requests_acked"] == 9 and figs["bad_frames"] == 0
    assert figs["bad_signature"] == 0 and figs["attitude_quaternion"] > 0
    assert res.summary["signing"]["rejected_total"]["unsigned_rejected"] == 0
    topics, msgs = _read(mcap)
    _check_channels(topics)
    q32 = res.q.astype(np.float32)
    n_tf = 0
    for _, tf in msgs["/fleet/transforms"]:
        for t in tf.transforms:
            k = _tick(t.timestamp.seconds, t.timestamp.nanos, spec.dt)
            i = int(t.child_frame_id.removeprefix("agent_"))
            assert np.array_equal(np.array([t.rotation.w, t.rotation.x, t.rotation.y,
                                            t.rotation.z], dtype=np.float32), q32[k, i])
            n_tf += 1
    assert n_tf >= 3 * 30 * 0.5 * 0.8
    theorem = msgs["/fleet/theorem"][0][1]
    assert theorem["summary"].startswith("no spec") and theorem["bound_s"] is None
    assert [e.id for e in msgs["/fleet/scene"][0][1].entities] == ["agent_0", "agent_1",
                                                                   "agent_2"]
    met = msgs["/fleet/metrics"][-1][1]
    assert met["V"] is None and met["V_guaranteed"] is None and met["agents_heard"] == 3
    assert met["disagreement"] is not None


def test_simulate_writes_run_mcap_of_its_samples(tmp_path: Path) -> None:
    """``fta-hil simulate`` (in process): run.mcap at 30 Hz of the recorded states, the
    quaternions exp(x) of trajectory.npz's rotation vectors at the decimated samples."""
    from fta_hil.core.scenarios import build_scenario
    from fta_hil.sim.engine import SimConfig
    from fta_hil.sim.run import run_scenario, write_outputs

    sc = build_scenario("paper-global")
    run = run_scenario(sc, SimConfig(dt=1e-3, duration=0.5))
    paths = write_outputs(run, tmp_path, plots=False)
    assert paths[-1] == tmp_path / "run.mcap"
    z = np.load(tmp_path / "trajectory.npz")
    topics, msgs = _read(tmp_path / "run.mcap")
    _check_channels(topics)
    idx = decimated(z["t"], 30.0)
    assert len(msgs["/fleet/transforms"]) == len(idx) == 16
    q = so3.quat_exp(z["x"])
    for k, (_, tf) in zip(idx, msgs["/fleet/transforms"], strict=True):
        assert [[t.rotation.w, t.rotation.x, t.rotation.y, t.rotation.z]
                for t in tf.transforms] == q[k].tolist()
    assert msgs["/fleet/theorem"][0][1]["bound_s"] == run.verdict.bound


def test_a_ground_station_behind_the_view_sees_the_fleet(tmp_path: Path) -> None:
    """``--live-forward``: a pymavlink ground station on 127.0.0.1:PORT (where the view relays
    the fleet) hears every vehicle's HEARTBEAT and reads a parameter of vehicle 2 through the
    view, while the view shows the run; the run still equals the reference."""
    from pymavlink import mavutil

    from tests.helpers import free_udp_port

    spec = _spec(duration=2.0, speed_factor=1.0)
    fwd = free_udp_port()
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{fwd}", source_system=255,
                                     source_component=190)
    plan = ViewPlan(live=True, port=0, sched="normal", forward=fwd, record=False)
    out: dict[str, Any] = {}
    th = threading.Thread(target=lambda: out.update(res=run_fleet(spec, tmp_path, view=plan)))
    th.start()
    try:
        heard: set[int] = set()
        while len(heard) < 3:  # each vehicle's HEARTBEAT, relayed (blocking reads: no sleep)
            m = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=10)
            assert m is not None, heard
            heard.add(m.get_srcSystem())
        gcs.mav.param_request_read_send(2, 1, b"FTA_GAIN", -1)
        while True:  # answered by vehicle 2 only, through the view
            m = gcs.recv_match(type="PARAM_VALUE", blocking=True, timeout=10)
            assert m is not None
            if m.param_id == "FTA_GAIN":
                break
        assert m.get_srcSystem() == 2 and m.param_value == pytest.approx(spec.params[1]["FTA_GAIN"])
    finally:
        th.join(60)
        gcs.close()
    res = out["res"]
    assert heard == {1, 2, 3} and res.equal_to_reference is True
    assert res.summary["view"]["forwarded_up"] >= 1 and "error" not in res.summary["view"]
