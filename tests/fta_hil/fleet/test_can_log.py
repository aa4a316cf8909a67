"""``fta-hil fleet --can-log FILE``: a CAN fleet's mesh traffic recorded with python-can's logger,
replayed into a virtual bus with ``can.LogReader``/``can.MessageSync``, gives a CanBus the
fleet's states (those of ``trajectory.npz``, to the frame's int16 quantisation); bad paths are
refused before anything starts, naming the option."""

from __future__ import annotations

import struct
import uuid
from pathlib import Path

import can
import numpy as np
import pytest

from bridge.mesh.base import INT16
from bridge.mesh.can_bus import KIND_STATE, CanBus, CanConfig, open_can
from fta_hil.cli import main
from fta_hil.cli.fleet import load_fleet_toml
from fta_hil.core.protocols import Discretisation
from fta_hil.core.scenarios import build_scenario
from fta_hil.errors import ConfigError
from fta_hil.fleet.launch import check_can_log, run_fleet
from fta_hil.fleet.spec import FleetSpec, PortPlan, spec_from_scenario


def _spec(transport: str = "can", duration: float = 0.3) -> FleetSpec:
    sc = build_scenario("paper-global")
    proto = sc.protocol.with_discretisation(Discretisation("implicit"))
    return spec_from_scenario(sc, duration=duration, dt=0.01, transport=transport,  # type: ignore[arg-type]
                              ports=PortPlan.free(sc.graph.n), protocol=proto, tlog=False)


def test_a_fleets_can_log_replays_to_its_states(tmp_path: Path) -> None:
    spec = _spec()
    log = tmp_path / "logs" / "mesh.blf"  # its folder is made
    res = run_fleet(spec, tmp_path / "run", can_log=log)
    assert res.equal_to_reference is True  # recording changes nothing in the run
    logged = list(can.LogReader(str(log)))
    s = res.summary["can_log"]
    assert s == {"path": str(log.resolve()), "format": "Vector BLF", "frames": len(logged),
                 "states": spec.n * spec.steps}
    # the frames decoded directly: every agent's state at every tick, as the trajectory has it
    direct: list[tuple[int, int, tuple[float, float, float]]] = []
    for m in logged:
        if (m.arbitration_id >> 16) & 0xF == KIND_STATE:
            c0, c1, c2, tick, _tail = struct.unpack("<hhhBB", bytes(m.data))
            direct.append((m.arbitration_id & 0xFF, tick, INT16.decode((c0, c1, c2))))
    x = np.load(tmp_path / "run" / "trajectory.npz")["x"]
    assert sorted((a, t) for a, t, _ in direct) == [
        (a, t) for a in range(spec.n) for t in range(spec.steps)]
    err = max(float(np.max(np.abs(np.array(v) - x[t, a]))) for a, t, v in direct)
    assert err <= INT16.step  # half a count of quantisation (+ float32 attitudes on MAVLink)
    # replayed into another virtual channel, as fast as it goes: a CanBus hears the same
    ch = "t" + uuid.uuid4().hex
    heard: list[tuple[int, int, tuple[float, float, float]]] = []
    with CanBus(CanConfig(channel=ch)) as rx:
        rx.attach(200, list(range(spec.n)))
        src = open_can("virtual", ch)
        try:
            for m in can.MessageSync(logged, timestamps=False):
                src.send(m)
                heard += [(g.sender, g.tick, g.x) for g in rx.poll(200)]
        finally:
            src.shutdown()
        assert rx.counters.get("accepted") == len(direct)
    assert heard == direct


def test_the_log_is_taken_on_the_workers_own_interface(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """A worker on another interface (here socketcand, through the loopback hub, as the pytest
    plugin's fta_can_bus runs it) records that bus, not an empty virtual channel of the same
    name: every state of the run is in the log."""
    from bridge.mesh.can_hub import CanHub

    spec = _spec(duration=0.2)
    log = tmp_path / "mesh.asc"
    with CanHub() as hub:
        monkeypatch.setenv("FTA_HIL_CAN_INTERFACE", "socketcand")
        monkeypatch.setenv("FTA_HIL_CAN_SOCKETCAND", hub.address)
        monkeypatch.setenv("FTA_HIL_CAN_CHANNEL", "fta-log-" + uuid.uuid4().hex)
        res = run_fleet(spec, tmp_path / "run", can_log=log)
        assert hub.frames > 0
    assert res.equal_to_reference is True
    assert res.summary["can_log"]["states"] == spec.n * spec.steps
    assert res.summary["can_log"]["frames"] == len(list(can.LogReader(str(log))))


@pytest.mark.parametrize(("name", "transport", "match"), [
    ("mesh.csv", "can", r"--can-log = '.*mesh\.csv' is not allowed; allowed: a writable file "
                        r"ending in \.asc, \.blf, \.log .*unknown ending '\.csv'"),
    ("mesh", "can", r"unknown ending '\(none\)'"),
    ("afile/mesh.asc", "can", r"afile/mesh\.asc' is not allowed.*(File exists|Not a directory)"),
    ("adir.log", "can", r"--can-log = .*adir\.log' is not allowed.*Is a directory"),
    ("mesh.asc", "loopback", r"only with --transport can"),
])
def test_can_log_refusals(tmp_path: Path, name: str, transport: str, match: str) -> None:
    (tmp_path / "afile").write_text("")
    (tmp_path / "adir.log").mkdir()
    with pytest.raises(ConfigError, match=match):
        check_can_log(tmp_path / name, transport)
    assert not (tmp_path / "mesh.asc").exists()


def test_can_log_refused_before_the_fleet_starts(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    with pytest.raises(ConfigError, match="--can-log"):
        run_fleet(_spec(), out, can_log=tmp_path / "mesh.mf4")
    assert not out.exists()  # nothing started, not even the output folder
    rc = main(["fleet", "--transport", "can", "--duration", "0.1", "--can-log",
               str(tmp_path / "x.trc"), "--out", str(out)])
    assert rc == 2 and "--can-log = " in capsys.readouterr().err and not out.exists()
    toml = tmp_path / "fleet.toml"
    toml.write_text('transport = "can"\ncan_log = "runs/mesh.asc"\n')
    assert load_fleet_toml(toml) == {"transport": "can", "can_log": Path("runs/mesh.asc")}
