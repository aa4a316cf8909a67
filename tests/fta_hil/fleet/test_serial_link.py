"""``--link serial`` (docs/hil.md, "Over a serial line"): an external controller's offboard link
on a serial line, as PX4 HITL uses one; flown by the example over a paced pty wire."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from fta_hil.errors import ConfigError, FleetError
from fta_hil.fleet.launch import reference_for, run_fleet
from fta_hil.fleet.spec import parse_device_option
from tests.fta_hil.fleet.test_external import EXAMPLE, _spec
from tests.helpers import ROOT, reaped


def _example_over(spec_file: Path, i: int, device: Path) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, str(EXAMPLE), "--spec", str(spec_file), "--agent",
                             str(i), "--idle-exit", "20", "--device", str(device)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT,
                            start_new_session=True)


@pytest.mark.parametrize("garbage", [(0.0, 0.0), (0.1, 0.3)])  # up: ~20 chunks, none hit: 0.08 %
def test_lockstep_over_a_serial_line_equals_the_reference_bit_for_bit(
        garbage: tuple[float, float], tmp_path: Path) -> None:
    """Paper Example 2, implicit, 0.2 s at 100 Hz: agent 1 flown by the example over its
    921600-baud pty line (the controller's end OUT/tty/agent1, in links.json before the workers
    start) equals the in-process reference bit for bit, also with seeded garbage injected both
    ways (the frames it hits are lost; lockstep's re-sends recover them). The summary's serial
    section: Example 2's stream fits the line (utilisation ~0.12 down, no overrun)."""
    spec = _spec(external=[1], link="serial")
    assert np.array_equal(reference_for(spec), reference_for(replace(spec, link="udp")))
    spec_file = tmp_path / "hil.json"
    spec_file.write_text(spec.to_json())
    out = tmp_path / "run"
    shown: list[list[dict[str, object]]] = []
    p = _example_over(spec_file, 1, out / "tty" / "agent1")
    with reaped(p):
        res = run_fleet(spec, out, on_links=shown.append, line_garbage=garbage, line_seed=5)
        text = p.communicate(timeout=60)[0]
    assert p.returncode == 0 and f"agent 1: answered {spec.steps} samples on serial" in text, text
    assert res.equal_to_reference is True and res.max_diff_to_reference == 0.0
    links = json.loads((out / "links.json").read_text())
    assert links["link"] == "serial" and shown == [links["agents"]]
    (ln,) = links["agents"]
    assert ln["agent"] == 1 and ln["sysid"] == 2 and ln["kind"] == "pty" and ln["baud"] == 921600
    assert ln["controller_device"].startswith("/dev/pts/")
    assert ln["controller_link"] == str(out / "tty" / "agent1")
    assert ln["udp"] == str(spec.ports.vehicle(1).offboard_remote)
    assert not (out / "tty" / "agent1").exists()  # the line is gone with the run
    s = json.loads((out / "summary.json").read_text())
    assert s["link"] == "serial" and s["equal_to_reference"] is True
    (ser,) = s["serial"]
    assert ser["agent"] == 1 and ser["kind"] == "pty" and ser["baud"] == 921600
    assert ser["bridge_device"] == ln["bridge_device"]
    assert ser["controller_device"] == ln["controller_device"]
    assert ser["capacity_bytes_per_tick"] == pytest.approx(921.6)
    assert ser["ticks"] == spec.steps - 1 and ser["error"] is None
    down, up = ser["to_controller"], ser["to_vehicle"]
    # per tick down: the own sample (44 bytes) and two relayed neighbours (32 each); up: one
    # SET_ATTITUDE_TARGET (51 bytes)
    assert down["bytes"] >= 108 * spec.steps and up["bytes"] >= 51 * spec.steps
    assert down["frames_relayed"] >= 3 * spec.steps and up["frames_relayed"] >= spec.steps
    if garbage == (0.0, 0.0):
        assert down["utilisation_max"] == pytest.approx(108 / 921.6)
        assert up["utilisation_max"] == pytest.approx(51 / 921.6)
        assert down["garbage_injected"] == up["garbage_injected"] == 0
        assert up["garbage_bytes"] == down["garbage_bytes"] == 0
    else:  # the garbage was counted where it arrived, each way
        assert down["garbage_injected"] > 0 and up["garbage_injected"] > 0
        assert down["garbage_bytes"] >= down["garbage_injected"]
        assert up["garbage_bytes"] >= up["garbage_injected"]
    assert ser["overruns"] == down["overruns"] == up["overruns"] == 0
    if garbage == (0.0, 0.0):  # (injected bursts count as bytes on the line)
        assert ser["utilisation_max"] < 0.5
    assert down["backlog_max_s"] < 0.01


def test_a_stream_a_9600_baud_line_cannot_carry_shows_as_utilisation_and_overruns(
        tmp_path: Path) -> None:
    """Real time at 100 Hz on a 9600-baud line (9.6 bytes per tick): the sample and the two
    relayed neighbours (108 bytes a tick) need ~11 times the line; the summary says so (and the
    backlog it built), no controller needed."""
    spec = _spec(mode="realtime", external=[1], link="serial", baud=9600, duration=0.3)
    res = run_fleet(spec, tmp_path / "run", compare=False)
    (ser,) = res.summary["serial"]
    down = ser["to_controller"]
    assert ser["baud"] == 9600 and ser["capacity_bytes_per_tick"] == pytest.approx(9.6)
    assert down["utilisation_max"] > 5 and down["utilisation_mean"] > 5
    assert ser["overruns"] == down["overruns"] > 0.5 * spec.steps
    assert ser["utilisation_max"] == down["utilisation_max"]
    assert down["backlog_max_bytes"] > 1000 and down["backlog_max_s"] > 1.0
    assert res.summary["link"] == "serial"


def test_a_device_given_by_path_is_relayed_directly(tmp_path: Path) -> None:
    """``devices``: the relay opens the named device itself (no pty wire of the fleet's, the
    line measured by the relay). The "device" here is a pty wire made by the test, standing
    in for a USB serial adapter; the example flies on its other end, bit for bit."""
    from bridge.serial_line import PtyWire

    with PtyWire(460800) as hw:
        spec = _spec(external=[1], link="serial", devices={"1": f"{hw.bridge_path}:460800"})
        spec_file = tmp_path / "hil.json"
        spec_file.write_text(spec.to_json())
        p = _example_over(spec_file, 1, Path(hw.controller_path))
        with reaped(p):
            res = run_fleet(spec, tmp_path / "run")
            text = p.communicate(timeout=60)[0]
    assert p.returncode == 0 and f"answered {spec.steps} samples" in text, text
    assert res.equal_to_reference is True
    links = json.loads((tmp_path / "run" / "links.json").read_text())
    assert links["agents"] == [{"agent": 1, "sysid": 2, "link": "serial", "baud": 460800,
                                "udp": str(spec.ports.vehicle(1).offboard_remote),
                                "kind": "device", "device": hw.bridge_path}]
    (ser,) = res.summary["serial"]
    assert ser["kind"] == "device" and ser["bridge_device"] == hw.bridge_path
    assert ser["controller_device"] is None and ser["baud"] == 460800
    down, up = ser["to_controller"], ser["to_vehicle"]
    assert down["utilisation_max"] == pytest.approx(108 / 460.8)  # measured by the relay
    assert up["utilisation_max"] == pytest.approx(51 / 460.8)
    assert "backlog_max_bytes" not in down and down["garbage_bytes"] is None
    assert up["frames_relayed"] >= spec.steps and ser["overruns"] == 0


def test_a_real_device_that_cannot_be_opened_names_the_agent_and_the_device(
        tmp_path: Path) -> None:
    spec = _spec(external=[1], link="serial", devices={"1": "/nonexistent/ttyACM9:57600"})
    with pytest.raises(FleetError, match=r"serial line of agent 1 \(sysid 2\): agent 1: cannot "
                       r"open serial device /nonexistent/ttyACM9 at 57600 baud"):
        run_fleet(spec, tmp_path / "run")
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert s["failed"] is True and "/nonexistent/ttyACM9" in s["error"]


def test_link_device_and_baud_are_checked() -> None:
    assert _spec(external=[1], link="serial", devices={1: "/dev/ttyACM0"}).devices == {
        "1": "/dev/ttyACM0"}  # (keys as JSON has them)
    assert parse_device_option("1=/dev/ttyACM0:921600") == (1, "/dev/ttyACM0:921600")
    bad: list[tuple[dict[str, object], str]] = [
        ({"link": "can"}, r"^link = 'can' is not allowed; allowed: udp \| serial$"),
        ({"link": "serial"}, r"^link = 'serial' is not allowed; allowed: udp, or serial with at "
                             r"least one external agent \(no agent is external"),
        ({"external": [1], "link": "serial", "baud": 12345},
         r"^baud = 12345 is not allowed; allowed: one of 9600, .*921600"),
        ({"external": [1], "link": "serial", "devices": {"0": "/dev/ttyACM0"}},
         r"^devices = \{'0': '/dev/ttyACM0'\} is not allowed; allowed: devices for the external "
         r"agents \[1\] only \(agent 0 is not external\)"),
        ({"external": [1], "devices": {"1": "/dev/ttyACM0"}},
         r"^devices = .* allowed: none with link = udp"),
        ({"external": [1], "link": "serial", "devices": {"1": "/dev/ttyACM0:7"}},
         r"^devices\[1\] = '/dev/ttyACM0:7' is not allowed; allowed: one of 9600"),
    ]
    for kw, msg in bad:
        with pytest.raises(ConfigError, match=msg):
            _spec(**kw)
    for text in ("/dev/ttyACM0", "x=/dev/ttyACM0", "1="):
        with pytest.raises(ConfigError, match=r"^--device = .* allowed: AGENT=PATH\[:BAUD\]"):
            parse_device_option(text)


def test_link_device_and_baud_from_the_command_line_and_toml(tmp_path: Path) -> None:
    from fta_hil.cli import build_parser
    from fta_hil.cli.fleet import fleet_spec_from_args, fleet_spec_from_file, reparse

    parser = build_parser()

    def spec_of(*argv: str) -> object:
        a = parser.parse_args(["fleet", *argv])
        return fleet_spec_from_args(reparse(parser, ["fleet", *argv], a))[0]

    s = spec_of("--external", "1,2", "--link", "serial", "--baud", "115200", "--device",
                "2=/dev/ttyUSB0:57600")
    assert (s.link, s.baud, s.devices) == ("serial", 115200, {"2": "/dev/ttyUSB0:57600"})  # type: ignore[attr-defined]
    for argv, msg in (
            (["--link", "serial"], r"^--link = 'serial' is not allowed; allowed: udp, or serial "
                                   r"with at least one external agent"),
            (["--external", "1", "--link", "serial", "--baud", "1000"],
             r"^--baud = 1000 is not allowed; allowed: one of 9600"),
            (["--external", "1", "--link", "serial", "--device", "0=/dev/ttyACM0"],
             r"^--device = \{'0': '/dev/ttyACM0'\} .*\(agent 0 is not external\)"),
            (["--external", "1", "--link", "serial", "--device", "1=/a", "--device", "1=/b"],
             r"^--device = '1=/b' is not allowed; allowed: one device per agent")):
        with pytest.raises(ConfigError, match=msg):
            spec_of(*argv)
    f = tmp_path / "hil.toml"
    f.write_text('[fleet]\nexternal = [1]\nlink = "serial"\nbaud = 460800\n'
                 'device = "1=/dev/ttyACM0"\nduration = 0.1\n')
    s = fleet_spec_from_file(f)
    assert (s.link, s.baud, s.devices) == ("serial", 460800, {"1": "/dev/ttyACM0"})
    f.write_text('[fleet]\nexternal = [1]\nlink = "serial"\ndevice = ["1=/dev/ttyACM0:9600"]\n')
    assert fleet_spec_from_file(f).devices == {"1": "/dev/ttyACM0:9600"}
    for body, msg in (('link = "rs232"', r"--spec key 'link' = 'rs232' is not allowed; allowed: "
                                         r"udp \| serial"),
                      ('external = [1]\nlink = "serial"\nbaud = "fast"',
                       r"--spec key 'baud' = 'fast' is not allowed; allowed: an integer"),
                      ("device = [1]", r"--spec key 'device' = \[1\] is not allowed; allowed: "
                                       r"AGENT=PATH\[:BAUD\]")):
        f.write_text(f"[fleet]\n{body}\n")
        with pytest.raises(ConfigError, match=msg):
            fleet_spec_from_file(f)
