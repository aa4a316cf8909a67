"""`fta-hil fleet`: launch a virtual fleet (options, TOML specs, the result table)."""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bridge.mesh.registry import MESH_BACKENDS, mesh_names
from fta_hil.cli.args import agent_list, host_arg, int_in, nonneg_float, positive_float, subparser
from fta_hil.cli.simulate import scenario_from_args
from fta_hil.core.protocols import DISC_KINDS
from fta_hil.core.rigid import PLANT_KINDS, PRESETS, plant_text
from fta_hil.core.scenarios import SCENARIOS
from fta_hil.errors import ConfigError

if TYPE_CHECKING:
    from fta_hil.core.scenarios import Scenario
    from fta_hil.core.sensing import SensorModel
    from fta_hil.fleet.spec import FleetSpec
    from fta_hil.view.plan import ViewPlan

__all__ = ["add_parser", "fleet_spec_from_file", "load_fleet_toml", "plant_options", "reparse",
           "result_rows", "run", "sensor_from_args", "signing_key_file", "spec_discretisation",
           "summary_rows", "view_plan"]


def _media() -> str:
    """What carries each mesh backend's states: ``"a, b, or c"`` (registry order)."""
    media = [b.medium for b in MESH_BACKENDS.values()]
    return media[0] if len(media) == 1 else ", ".join(media[:-1]) + ", or " + media[-1]


def _spanning() -> str:
    return " | ".join(mesh_names(lambda b: b.spans_processes))


#: the measurement model's options, by the :class:`fta_hil.core.sensing.SensorModel` field
_SENSOR_OPTIONS = {"att_noise": "--att-noise", "gyro_noise": "--gyro-noise",
                   "gyro_bias": "--gyro-bias", "delay": "--sensor-delay", "seed": "--sensor-seed"}


def _sensor_option(key: str) -> type:
    """The type of the measurement model's option for :class:`SensorModel` field ``key``: the
    model's own check (:func:`fta_hil.core.sensing.sensor_model`), named as the option."""
    from fta_hil.core.sensing import sensor_model

    opt = _SENSOR_OPTIONS[key]

    def conv(text: str) -> Any:
        v: Any = text  # not a number: the model's check names it
        with contextlib.suppress(ValueError):
            v = int(text) if key in ("delay", "seed") else float(text)
        try:
            sensor_model({key: v}, fields=_SENSOR_OPTIONS)
        except ConfigError as e:
            raise argparse.ArgumentTypeError(str(e)) from None
        return v

    conv.__name__ = opt
    return conv  # type: ignore[return-value]


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """The command's options."""
    f = sub.add_parser("fleet", help="launch a virtual fleet: MAVLink vehicles, firmware "
                       "controllers, a Zenoh/CAN/loopback mesh",
                       description="Launch a virtual fleet (default: the paper's Example 2, 3 "
                       "agents, lockstep, implicit discretisation). Each agent is a simulated plant "
                       "speaking MAVLink 2 on loopback UDP (PX4 SITL ports: offboard 14580+i <-> "
                       "14540+i, ground station 14550) and a firmware controller behind its "
                       "offboard link; neighbour states travel over the chosen mesh. Writes "
                       "summary.json, trajectory.npz, plots, a .tlog per vehicle and run.mcap (Foxglove; "
                       "--live serves it while the fleet runs: docs/live.md).")
    f.add_argument("--spec", type=Path, help="a TOML fleet spec: keys are these options' long "
                   "names with '_' for '-' (e.g. agents = 8, graph = \"ring\"); flags given on "
                   "the command line override it")
    f.add_argument("--write-spec", type=Path, help="write the worker spec (JSON) and exit: "
                   "for `fta-hil agent` processes started by hand or on other hosts")
    f.add_argument("--scenario", choices=sorted(SCENARIOS), help="default paper-global")
    f.add_argument("--graph", help="custom fleet graph (as for simulate)")
    f.add_argument("--agents", type=int, help="custom fleet size")
    f.add_argument("--lipschitz-agents", type=agent_list, default=[0],
                   help="0-based agents on the linear law, comma-separated; the others run the "
                   "sign law (default 0)")
    f.add_argument("--gain", type=positive_float("--gain"),
                   help="every agent's gain: sign rate in rad/s, linear slope in 1/s (default 1)")
    f.add_argument("--seed", type=int, help="seed of random graphs and attitudes (default 0)")
    f.add_argument("--init-angle", type=positive_float("--init-angle"), default=0.8 * math.pi,
                   help="largest initial rotation angle of a custom fleet (rad, < pi)")
    f.add_argument("--transport", choices=mesh_names(), default="loopback",
                   help=f"the neighbour mesh: {_media()} (default loopback)")
    f.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep",
                   help="lockstep: time advances when every controller answered (deterministic, "
                   "equals the reference bit for bit); realtime: wall-clock loops at --rate, "
                   "deadline misses, jitter and latency measured")
    f.add_argument("--rate", type=positive_float("--rate"), default=100.0,
                   help="control rate, Hz (lockstep: at most 1000)")
    f.add_argument("--duration", type=positive_float("--duration"), help="simulated s (default 4)")
    f.add_argument("--speed-factor", type=nonneg_float("--speed-factor"), default=0.0,
                   help="lockstep pacing: simulated seconds per wall second (1 = real time, for "
                   "ground stations; 0 = as fast as possible, the default)")
    f.add_argument("--idle", choices=("sleep", "spin"), default="sleep",
                   help="real time: between ticks each worker sleeps (the default) or spins "
                   "(a whole core per worker: see docs/fleet.md)")
    f.add_argument("--workers", type=int_in("--workers", 1), default=1,
                   help=f"worker processes ({_spanning()} for > 1; default 1)")
    f.add_argument("--zenoh-mode", choices=("peer", "router"), default="peer",
                   help="peer: workers connect to the workers of their neighbours; router: "
                   "one router session in the launcher (default peer)")
    f.add_argument("--discretisation", choices=DISC_KINDS,
                   default="implicit", help="of the sign law in the firmware (default implicit)")
    f.add_argument("--gcs-port", type=int_in("--gcs-port", 1024, 65535), default=14550,
                   help="ground-station UDP port on --gcs-host (default 14550)")
    f.add_argument("--gcs-host", type=host_arg("--gcs-host"), default="127.0.0.1",
                   help="the ground station's address (an IP literal; default 127.0.0.1). "
                   "Another host's address makes each vehicle's ground-station socket bind every "
                   "interface and send there: the run leaves the machine (printed, and in "
                   "summary.json: network)")
    f.add_argument("--gcs", choices=("udp", "zenoh"), default="udp",
                   help="the vehicles' ground-station links: udp (to --gcs-host:--gcs-port, the "
                   "default) or zenoh (--transport zenoh: over the mesh's router, for fta-hil "
                   "gcs-bridge on the ground station's host; docs/hosts.md)")
    f.add_argument("--port-offset", type=int, default=0,
                   help="added to every vehicle port base (run two fleets side by side)")
    f.add_argument("--fault-drop", type=float, default=0.0, metavar="P",
                   help="real time: lose each mesh state message on each edge with probability P")
    f.add_argument("--fault-delay", type=float, default=0.0, metavar="S",
                   help="real time: deliver mesh state messages S seconds late")
    f.add_argument("--fault-kill", action="append", default=None, metavar="K@T[:T2]",
                   help=f"real time, {' | '.join(mesh_names(lambda b: b.kills))}: SIGKILL "
                   "agent K's process at T s, restart it at T2 s "
                   "(repeatable)")
    f.add_argument("--fault-seed", type=int, default=0,
                   help="seed of the message-loss draws (default 0)")
    f.add_argument("--signing-key", type=Path, metavar="FILE",
                   help="MAVLink 2 signing: every vehicle and offboard link signs what it sends "
                   "and vehicles refuse unsigned, badly signed and replayed frames. FILE holds "
                   "the 32-byte key: 32 raw bytes or 64 hex characters (a MAVProxy or "
                   "QGroundControl passphrase's key is its SHA-256; see docs/ground-station.md)")
    f.add_argument("--external", metavar="AGENTS",
                   help="agents whose controller is your program, not the fleet's (e.g. 1, 0,2, "
                   "0-3, all): their vehicles stream to 127.0.0.1:14540+i as PX4 SITL does and "
                   "relay the neighbours' states there; lockstep waits for each answer "
                   "(docs/hil.md)")
    f.add_argument("--external-timeout", type=positive_float("--external-timeout"), default=30.0,
                   metavar="S", help="lockstep: how long a vehicle waits for its external "
                   "controller's answer to one sample before the run fails (default 30 s)")
    f.add_argument("--controller", choices=("program", "micropython"), default="program",
                   help="what flies the external agents: program (yours, started by you; the "
                   "default) or micropython (the fleet runs the on-board program, "
                   "firmware_model/main.py, as one micropython process per agent; without "
                   "--external: every agent; docs/firmware.md)")
    f.add_argument("--micropython-heap", default="96k", metavar="SIZE",
                   help="the MicroPython controllers' heap, as micropython -X heapsize takes it "
                   "(bytes, or 64k, 2m; default 96k: the program loaded from .mpy and 32 KiB for its run)")
    f.add_argument("--link", choices=("udp", "serial"), default="udp",
                   help="the external controllers' offboard link: udp (PX4 SITL's 14540+i, the "
                   "default) or serial (MAVLink on a serial line, as PX4 HITL: a pty pair per "
                   "agent paced at --baud, its controller end linked as OUT/tty/agentI, or a "
                   "--device); where each controller connects goes to OUT/links.json")
    f.add_argument("--device", action="append", default=None, metavar="AGENT=PATH[:BAUD]",
                   help="--link serial: a real serial device for external agent AGENT (e.g. "
                   "1=/dev/ttyACM0:921600) instead of a pty line (repeatable)")
    f.add_argument("--baud", type=int, default=921600,
                   help="--link serial: the lines' baud rate, 8N1 (default 921600, as PX4 HITL)")
    f.add_argument("--can-log", type=Path, metavar="FILE",
                   help="--transport can: record the mesh's CAN frames to FILE with python-can's "
                   "logger for its ending: .asc (Vector ASC), .blf (Vector BLF), .log (candump); "
                   "read it with can.LogReader, decode it with bridge/mesh/fta_state.dbc")
    # -- the measurement model (docs/sensors.md) --
    f.add_argument("--att-noise", type=_sensor_option("att_noise"), metavar="RAD",
                   help="attitude-estimate noise: per-axis standard deviation of the body-frame "
                   "rotation error of what each vehicle reports (rad; default 0, or the "
                   "scenario's)")
    f.add_argument("--gyro-noise", type=_sensor_option("gyro_noise"), metavar="RAD_S",
                   help="gyro white noise, per-axis standard deviation (rad/s; default 0)")
    f.add_argument("--gyro-bias", type=_sensor_option("gyro_bias"), metavar="RAD_S",
                   help="gyro bias: per-axis standard deviation of each agent's constant bias, "
                   "drawn once per agent (rad/s; default 0)")
    f.add_argument("--sensor-delay", type=_sensor_option("delay"), metavar="TICKS",
                   help="sensor-to-controller delay in control periods (default 0)")
    f.add_argument("--sensor-seed", type=_sensor_option("seed"), metavar="SEED",
                   help="seed of the sensor noise (default 0, or the scenario's)")
    # -- end of the measurement model --
    # ---- the plant (docs/plant.md) ----
    f.add_argument("--plant", choices=PLANT_KINDS, default=None,
                   help="kinematic: the paper's model, the commanded body rates are the body "
                   "rates (the default; a scenario may say otherwise); rigid: Euler's equations "
                   "behind a PX4-style rate loop (P, I, D, FF per axis)")
    f.add_argument("--inertia", metavar="J", default=None,
                   help=f"--plant rigid: {' | '.join(PRESETS)} (the default: quadrotor), "
                   "Jxx,Jyy,Jzz or 9 numbers of a symmetric 3x3 (kg m^2, body FRD)")
    f.add_argument("--torque-limit", metavar="N_M", default=None,
                   help="--plant rigid: full-scale torque per axis, one number or X,Y,Z (N m; "
                   "default the preset's)")
    f.add_argument("--rate-loop-hz", type=nonneg_float("--rate-loop-hz"), default=None,
                   help="--plant rigid: the rate loop's rate, a whole multiple of --rate "
                   "(default the preset's, 400 Hz for quadrotor, to whole sub-steps)")
    f.add_argument("--rate-param", action="append", default=None, metavar="NAME=VALUE",
                   help="--plant rigid: a PX4 rate-loop parameter (MC_ROLLRATE_P=0.2, ...; "
                   "repeatable); the vehicles serve them over PARAM (fta-hil params --rate-loop)")
    f.add_argument("--no-tlog", action="store_true", help="do not record a .tlog per vehicle")
    f.add_argument("--live", action="store_true",
                   help="live Foxglove view: an `fta-hil view` process reads the vehicles' "
                   "ground-station streams (it takes --gcs-port) and serves them on "
                   "ws://127.0.0.1:--live-port, recording the MCAP from what it received "
                   "(docs/live.md)")
    f.add_argument("--live-port", type=int_in("--live-port", 0, 65535), default=8765,
                   help="--live: the Foxglove WebSocket port on 127.0.0.1 (default 8765; 0: any "
                   "free one)")
    f.add_argument("--live-forward", type=int_in("--live-forward", 1024, 65535), metavar="PORT",
                   help="--live: the view relays the fleet to a ground station listening on "
                   "127.0.0.1:PORT and back (QGroundControl with a UDP link on PORT: both at "
                   "once; docs/live.md)")
    f.add_argument("--view-rate", type=positive_float("--view-rate"), default=30.0,
                   help="frames per simulated second of the view and of run.mcap (default 30)")
    f.add_argument("--mcap", type=Path, metavar="FILE",
                   help="where the run's MCAP goes (default OUT/run.mcap)")
    f.add_argument("--no-mcap", action="store_true", help="do not write the run's MCAP")
    f.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    f.add_argument("--out", type=Path, default=Path("runs/fleet"),
                   help="output folder (default runs/fleet)")
    f.add_argument("--json", action="store_true", help="print summary.json instead of the table")


_FLEET_KEYS = {
    "scenario", "graph", "agents", "lipschitz_agents", "gain", "seed", "init_angle", "transport",
    "mode", "rate", "duration", "speed_factor", "idle", "workers", "discretisation", "gcs_port",
    "gcs_host", "port_offset", "no_tlog", "no_plots", "out", "zenoh_mode", "signing_key", "external",
    "external_timeout", "controller", "micropython_heap", "link", "device", "baud", "gcs",
    "can_log", "live", "live_port", "live_forward", "view_rate", "mcap", "no_mcap",
    "att_noise", "gyro_noise", "gyro_bias", "sensor_delay", "sensor_seed",  # docs/sensors.md
    "plant", "inertia", "torque_limit", "rate_loop_hz", "rate_param",  # docs/plant.md
}

def sensor_from_args(a: argparse.Namespace, sc: Scenario, steps: int) -> SensorModel:
    """The measurement model the options describe: each option given overrides the scenario's
    setting; checked (named as the option) before anything starts."""
    from dataclasses import asdict

    from fta_hil.core.sensing import sensor_model

    values = asdict(sc.sensor)
    for key, opt in _SENSOR_OPTIONS.items():
        v = getattr(a, opt[2:].replace("-", "_"), None)
        if v is not None:
            values[key] = v
    model = sensor_model(values, fields=_SENSOR_OPTIONS)
    model.check_steps(steps, "--sensor-delay")
    return model


def load_fleet_toml(path: Path, parser: argparse.ArgumentParser | None = None) -> dict[str, object]:
    """A TOML fleet spec as option values; unknown keys are refused by name, and (given the
    ``fleet`` sub-parser) each value is checked as its command-line option would be."""
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib  # type: ignore[no-redef,import-not-found,unused-ignore]
    try:
        data = tomllib.loads(path.read_text())
    except OSError as e:
        raise ConfigError("--spec", str(path), "a readable TOML file", e.strerror or "") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError("--spec", str(path), "valid TOML", str(e)) from None
    data = data.get("fleet", data)
    if not isinstance(data, dict):
        raise ConfigError("--spec [fleet]", data, "a table of options")
    out: dict[str, object] = {}
    for k, v in data.items():
        key = k.replace("-", "_")
        if key not in _FLEET_KEYS:
            raise ConfigError(f"--spec key {k!r}", v, ", ".join(sorted(_FLEET_KEYS)))
        if key in ("out", "signing_key", "can_log", "mcap"):  # relative paths: to the working directory
            v = Path(str(v))
        if key == "external" and isinstance(v, list):  # a list of indices: the option's A,B
            if not all(isinstance(t, int) and not isinstance(t, bool) for t in v):
                raise ConfigError(f"--spec key {k!r}", v, "a list of 0-based agent indices, or "
                                  "a string such as \"0,2\", \"0-3\" or \"all\"")
            v = ",".join(str(t) for t in v)
        elif key == "external" and isinstance(v, int) and not isinstance(v, bool):
            v = str(v)
        if key in ("inertia", "torque_limit") and isinstance(v, list):  # the option's a,b,c
            flat = [t for r in v for t in (r if isinstance(r, list) else [r])]
            if not all(isinstance(t, (int, float)) and not isinstance(t, bool) for t in flat):
                raise ConfigError(f"--spec key {k!r}", v, "numbers: [x, y, z] or a 3x3 list")
            v = ",".join(repr(float(t)) for t in flat)
        if key == "rate_param":  # a table NAME = value, or "NAME=VALUE" strings as the option
            table = [f"{n}={val!r}" for n, val in v.items()] if isinstance(v, dict) else v
            out[key] = _strings(k, table, "a table NAME = value, e.g. { MC_ROLLRATE_P = 0.2 }")
            continue
        if key == "device":  # "1=/dev/ttyACM0" or a list of them, as --device takes
            out[key] = _strings(k, v, "AGENT=PATH[:BAUD] or a list of them, e.g. "
                                "[\"1=/dev/ttyACM0:921600\"]")
            continue
        if key == "lipschitz_agents" and isinstance(v, list):
            if not all(isinstance(t, int) and not isinstance(t, bool) for t in v):
                raise ConfigError(f"--spec key {k!r}", v, "a list of 0-based agent indices")
            v = [int(t) for t in v]
        if parser is not None:
            v = _check_toml_value(parser, k, key, v)
        out[key] = v
    return out


def _strings(k: str, v: object, allowed: str) -> list[str]:
    """A TOML value that is one string or a list of them, as a list (a repeatable option)."""
    items = [v] if isinstance(v, str) else v
    if not isinstance(items, list) or not all(isinstance(t, str) for t in items):
        raise ConfigError(f"--spec key {k!r}", v, allowed)
    return list(items)


def _check_toml_value(parser: argparse.ArgumentParser, k: str, key: str, v: object) -> object:
    """``v`` for option ``key`` converted and checked as the command line would (its type,
    choices and range); a bad value is one :class:`ConfigError` naming the key."""
    act = next(a for a in parser._actions if a.dest == key)
    field = f"--spec key {k!r}"
    if act.nargs == 0:  # a flag such as --no-tlog
        if not isinstance(v, bool):
            raise ConfigError(field, v, "true or false")
        return v
    if isinstance(v, bool) or (isinstance(v, (dict, list)) and key != "lipschitz_agents"):
        raise ConfigError(field, v, f"what --{key.replace('_', '-')} takes (not true/false, "
                          "not a list or table)")
    if act.choices is not None:
        if v not in act.choices:
            raise ConfigError(field, v, " | ".join(map(str, act.choices)))
        return v
    conv = act.type
    if key == "lipschitz_agents" or isinstance(v, Path) or conv is None or conv is Path:
        if conv is None and not isinstance(v, str):
            raise ConfigError(field, v, "a string")
        return v
    if conv is int and not isinstance(v, int):
        raise ConfigError(field, v, "an integer")
    try:
        return conv(str(v))  # type: ignore[operator]
    except (argparse.ArgumentTypeError, ValueError) as e:
        raise ConfigError(field, v, str(e).split("allowed: ")[-1]) from None


def run(a: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from fta_hil.fleet.launch import check_can_log, run_fleet

    spec, sc = fleet_spec_from_args(a)
    check_can_log(a.can_log, a.transport)
    view = view_plan(a)  # checked by run_fleet before anything starts
    if a.write_spec is not None:
        a.write_spec.parent.mkdir(parents=True, exist_ok=True)
        a.write_spec.write_text(spec.to_json())
        print(f"wrote the spec of {spec.n} agents to {a.write_spec}")
        return 0
    from fta_hil.fleet.links import ExternalLinks

    def show_links(links: list[dict[str, Any]]) -> None:  # (stderr under --json: stdout is JSON)
        to = sys.stderr if a.json else sys.stdout
        for d in links:
            print(ExternalLinks.text(d), file=to, flush=True)
        print(f"(also in {a.out / 'links.json'})", file=to, flush=True)

    from fta_hil.fleet.network import fleet_endpoints, network_section, notes

    for line in notes(network_section(fleet_endpoints(spec))):
        print(line, file=sys.stderr if a.json else sys.stdout, flush=True)
    res = run_fleet(spec, a.out, workers=a.workers, zenoh_mode=a.zenoh_mode, on_links=show_links,
                    can_log=a.can_log, view=view)
    s = res.summary
    if not a.no_plots:
        from fta_hil.plots import write_fleet_plots

        write_fleet_plots(res, a.out)
    if a.json:
        print(json.dumps(s, indent=2))
    else:
        rows = summary_rows(s, spec, sc, a)
        w = max(len(k) for k, _ in rows)
        print("\n".join(f"{k:<{w}}  {v}" for k, v in rows))
        mcap = (s.get("view") or {}).get("mcap")
        print(f"wrote summary.json, trajectory.npz{'' if a.no_tlog else ', tlog/'}"
              f"{', ' + Path(mcap).name if mcap else ''} to {a.out}")
    return 0 if s["equal_to_reference"] or a.mode == "realtime" else 1


def view_plan(a: argparse.Namespace) -> ViewPlan:
    """The run's view from ``--live``, ``--live-port``, ``--view-rate``, ``--mcap`` and
    ``--no-mcap``."""
    from fta_hil.view.plan import ViewPlan

    if a.no_mcap and a.mcap is not None:
        raise ConfigError("--no-mcap", True, "without --mcap", f"--mcap {a.mcap} asks for one")
    if a.live_forward is not None and not a.live:
        raise ConfigError("--live-forward", a.live_forward, "with --live")
    return ViewPlan(live=a.live, port=a.live_port, rate=a.view_rate, record=not a.no_mcap,
                    mcap=a.mcap, forward=a.live_forward)


def fleet_spec_from_args(a: argparse.Namespace) -> tuple[FleetSpec, Scenario]:
    """The fleet spec the options describe (and the scenario it came from); every value is
    checked here, before anything starts."""
    from fta_hil.core.protocols import Discretisation
    from fta_hil.fleet.fault_plan import Faults, Kill
    from fta_hil.fleet.spec import (
        PortPlan,
        check_link,
        heap_bytes,
        parse_agent_set,
        parse_device_option,
        spec_from_scenario,
    )

    if a.rate > 1000.0:
        raise ConfigError("--rate", a.rate, "<= 1000 Hz in lockstep (ticks travel as time_boot_ms)")
    dt = 1.0 / a.rate
    if a.graph is None and a.scenario is None:
        a.scenario = "paper-global"
    ns = argparse.Namespace(**vars(a))
    ns.dt, ns.tol, ns.integrator, ns.engine, ns.protocol = dt, None, "so3", "numpy", 1
    ns.lipschitz_kind, ns.lipschitz_gain, ns.limit = "linear", 1.0, math.inf
    sc, _ = scenario_from_args(ns)
    proto = sc.protocol.with_discretisation(Discretisation(a.discretisation))
    ports = PortPlan.for_fleet(sc.graph.n, offset=a.port_offset, gcs_port=a.gcs_port,
                               gcs_host=a.gcs_host)
    duration = a.duration if a.duration is not None else 4.0
    key_file = signing_key_file(a.signing_key)
    faults = Faults(a.fault_drop, a.fault_delay, a.fault_seed,
                    tuple(Kill.parse(k) for k in (a.fault_kill or [])))
    faults.check(n=sc.graph.n, duration=duration, mode=a.mode, transport=a.transport)
    external = [] if a.external is None else parse_agent_set(a.external, sc.graph.n, "--external")
    if a.controller == "micropython" and a.external is None:
        external = list(range(sc.graph.n))  # every agent's controller on MicroPython
    heap_bytes(a.micropython_heap, "--micropython-heap")
    devices: dict[str, str] = {}
    for text in a.device or []:
        agent, path = parse_device_option(text)
        if str(agent) in devices:
            raise ConfigError("--device", text, "one device per agent", f"agent {agent} has "
                              f"{devices[str(agent)]!r} already")
        devices[str(agent)] = path
    check_link(a.link, devices, a.baud, external, fields=("--link", "--device", "--baud"))
    plant = plant_options(a, sc, dt)
    spec = spec_from_scenario(sc, duration=duration, dt=dt, transport=a.transport, ports=ports,
                              protocol=proto, tlog=not a.no_tlog, speed_factor=a.speed_factor,
                              idle=a.idle,
                              mode=a.mode, faults=faults.to_dict() if faults.active else None,
                              signing_key_file=key_file, external=external,
                              external_timeout=a.external_timeout, controller=a.controller,
                              micropython_heap=a.micropython_heap, link=a.link,
                              devices=devices, baud=a.baud, plant=plant,
                              sensor=sensor_from_args(a, sc, round(duration / dt)))
    if a.gcs != "udp":
        if a.transport != "zenoh":
            raise ConfigError("--gcs", a.gcs, "udp, or zenoh with --transport zenoh",
                              f"--transport {a.transport}: the relays join the mesh's router")
        if a.write_spec is None and a.zenoh_mode != "router":
            raise ConfigError("--gcs", a.gcs, "udp, or zenoh with --zenoh-mode router",
                              "fta-hil gcs-bridge joins the launcher's router")
        from dataclasses import replace

        spec = replace(spec, gcs=a.gcs)
    return spec, sc


_PLANT_OPTIONS = {"plant": "--plant", "inertia": "--inertia", "torque_limit": "--torque-limit",
                  "rate_loop_hz": "--rate-loop-hz", "rate_params": "--rate-param"}


def _numbers(option: str, text: str, allowed: str) -> list[float]:
    try:
        return [float(t) for t in text.split(",")]
    except ValueError:
        raise ConfigError(option, text, allowed) from None


def plant_options(a: argparse.Namespace, sc: Scenario, dt: float) -> dict[str, Any]:
    """The plant's spec fields from the options over the scenario's (``Scenario.plant``),
    checked now with the options named (``--inertia = ...``)."""
    from fta_hil.core.rigid import plant_of

    out: dict[str, Any] = dict(sc.plant)
    if a.plant is not None:
        out["plant"] = a.plant
    if a.inertia is not None:
        t = a.inertia.strip()
        out["inertia"] = t if t in PRESETS else _numbers(
            "--inertia", t, f"{' | '.join(PRESETS)}, Jxx,Jyy,Jzz or 9 numbers (kg m^2)")
    if a.torque_limit is not None:
        tl = _numbers("--torque-limit", a.torque_limit, "N m > 0: one number or X,Y,Z")
        out["torque_limit"] = tl[0] if len(tl) == 1 else tl
    if a.rate_loop_hz is not None:
        out["rate_loop_hz"] = a.rate_loop_hz
    if a.rate_param:
        rp: dict[str, float] = dict(out.get("rate_params", {}))
        for text in a.rate_param:
            name, eq, val = text.partition("=")
            try:
                rp[name.strip()] = float(val)
            except ValueError:
                raise ConfigError("--rate-param", text, "NAME=VALUE, e.g. MC_ROLLRATE_P=0.2"
                                  ) from None
            if not eq:
                raise ConfigError("--rate-param", text, "NAME=VALUE, e.g. MC_ROLLRATE_P=0.2")
        out["rate_params"] = rp
    plant_of(out, dt, names=_PLANT_OPTIONS)
    return out


def fleet_spec_from_file(path: Path) -> FleetSpec:
    """The fleet spec that ``fta-hil fleet`` runs for ``path``: a TOML fleet spec (``--spec``),
    the JSON of ``--write-spec``, or a run's output folder (its ``spec.json``). For programs
    that join a fleet from outside (``examples/firmware_over_mavlink.py``)."""
    from fta_hil.cli import build_parser
    from fta_hil.fleet.spec import FleetSpec

    p = path / "spec.json" if path.is_dir() else path
    if p.suffix == ".toml":
        parser = build_parser()
        a = reparse(parser, ["fleet", "--spec", str(p)], parser.parse_args(["fleet", "--spec", str(p)]))
        return fleet_spec_from_args(a)[0]
    try:
        return FleetSpec.from_json(p.read_text())
    except OSError as e:
        raise ConfigError("spec", str(p), "a readable TOML or JSON fleet spec, or a run folder",
                          e.strerror or "") from None
    except (ValueError, KeyError, TypeError) as e:
        raise ConfigError("spec", str(p), "a TOML fleet spec or a JSON spec written by fta-hil "
                          "fleet", f"{type(e).__name__}: {e}") from None


def summary_rows(s: dict[str, Any], spec: FleetSpec, sc: Scenario,
                 a: argparse.Namespace) -> list[tuple[str, str]]:
    """The result table of a fleet run: (label, value) rows from its summary."""
    return result_rows(s, spec, graph=sc.graph.describe(), workers=a.workers, rate=a.rate,
                       discretisation=a.discretisation)


def spec_discretisation(spec: FleetSpec) -> str:
    """The name of the sign law's discretisation in the spec's firmware (``FTA_DISC``)."""
    from firmware_model.laws import DISCS

    code = int(spec.params[0]["FTA_DISC"]) if spec.params else -1
    return next((str(name) for c, name, _ in DISCS if int(c) == code), str(code))


def result_rows(s: dict[str, Any], spec: FleetSpec, *, graph: str, workers: int, rate: float,
                discretisation: str) -> list[tuple[str, str]]:
    """The result table from a summary (``fleet``'s, ``join``'s): (label, value) rows."""
    T = s["convergence_time"]
    rows = [
        ("fleet", f"{spec.n} agents, {graph}"
                  + (f"; external controllers: agents {spec.external}" if spec.external else "")),
        ("transport", f"{spec.transport}, {workers} worker(s), {spec.mode}, "
                      f"{rate:g} Hz, {discretisation}"),
        ("theorem", theorem_text(s)),
        ("measured T", "not within tol" if T is None else f"{T:.4g} s (tol {s['tol']:.3g} rad)"),
        ("final disagreement", f"{s['final_disagreement']:.3e} rad"),
        ("equals reference", "not compared" if s["max_abs_diff_to_reference"] is None else
         f"{s['equal_to_reference']} (max |diff| {s['max_abs_diff_to_reference']:.3g})"),
        ("throughput", f"{s['agent_ticks_per_s']:.0f} agent-ticks/s (wall {s['wall_time_s']:.2f} s)"),
    ]
    sn = s.get("sensor")
    if sn:
        rows.append(("sensors", f"att {sn['att_noise']:g} rad, gyro {sn['gyro_noise']:g} rad/s "
                                f"+ bias {sn['gyro_bias']:g}, delay {sn['delay']} ticks: estimate "
                                f"error mean {sn['estimate_error_mean_rad']:.3g} rad, max "
                                f"{sn['estimate_error_max_rad']:.3g}"))
    pl = plant_text(s.get("plant") or {})
    if pl is not None:
        rows[2] = ("theorem", f"{rows[2][1]} (the paper's, for the kinematic plant)")
        rows.append(("plant", pl))
    net = s.get("network") or {}
    if net.get("non_loopback"):
        rows.append(("network", ", ".join(f"{e['field']} {e['address']}"
                                          for e in net["non_loopback"]) + " (not loopback)"))
    sg = s["signing"]
    if sg["enabled"]:
        rej = sg["rejected_total"]
        rows.append(("signing", f"on; refused: {rej['unsigned_rejected']} unsigned, "
                                f"{rej['bad_signature']} bad signature, {rej['replayed']} replayed"))
    vw = s.get("view")
    if vw:
        rows.append(("view", view_text(vw)))
    cl = s.get("can_log")
    if cl:
        rows.append(("CAN log", f"{cl['frames']} frames ({cl['states']} states), {cl['format']}: "
                                f"{cl['path']}"))
    rt = s.get("realtime")
    if rt:
        d = s["max_abs_diff_to_reference"]
        rows[5] = ("vs lockstep reference", "not compared" if d is None else f"max |q - q_ref| {d:.3g}")
        miss = f"{rt['deadline_misses']} ({100 * rt['miss_fraction']:.2f} %)"
        if rt.get("skipped_ticks"):
            miss += f", of which {rt['skipped_ticks']} skipped after stalls"
        rows.append(("deadline misses", miss))
        rows += timing_rows(rt)
    mpy = [c for c in s.get("controllers") or [] if c["kind"] == "micropython"]
    if mpy:
        heaps = [c["stats"]["heap"] for c in mpy if c.get("stats") and c["stats"].get("heap")]
        text = (f"{len(mpy)} micropython process(es), heap {mpy[0]['heap']}, link "
                f"{mpy[0]['link']['kind']}")
        if heaps:
            text += (f"; high water {max(h['high_water'] for h in heaps) / 1024:.1f} KiB, "
                     f"{max(h['collections_per_s'] for h in heaps):.2g} collections/s, longest "
                     f"pause {max(h['pause_max_us'] for h in heaps) / 1e3:.2f} ms")
        rows.append(("controllers", text))
    for ln in s.get("serial") or []:
        dn, up = ln["to_controller"], ln["to_vehicle"]

        def util(w: dict[str, Any]) -> str:
            if w["utilisation_max"] is None:
                return "no ticks"
            return f"{w['utilisation_max']:.3g} max / {w['utilisation_mean']:.3g} mean"

        rows.append((f"serial, agent {ln['agent']}",
                     f"{ln['controller_device'] or ln['bridge_device']} at {ln['baud']} baud: "
                     f"{dn['bytes']} B down (utilisation {util(dn)}), {up['bytes']} B up "
                     f"({util(up)}), {ln['overruns']} overrun ticks"
                     + (f", garbage {up['garbage_bytes']} B skipped" if up["garbage_bytes"] else "")))
    fr = s.get("faults")
    if fr:
        row = ("faults", f"drop {fr['drop']:g}, delay {fr['delay_s'] * 1e3:g} ms: "
                         f"{fr['mesh_dropped']} states lost, {fr['mesh_delayed']} delayed")
        if rt:
            rows[5] = row
        else:  # lockstep with a delay still compares with the reference
            rows.append(row)
        for kr in fr["kills"]:
            noticed = kr["max_noticed_after_periods"]
            txt = (f"killed at {kr['killed_s']:.3f} s; neighbours {kr['neighbours']} noticed "
                   + ("(not all)" if not kr["all_noticed"] or noticed is None
                      else f"within {noticed:.2f} periods"))
            if kr.get("restart") is not None:
                txt += f"; restarted at {kr['restart']:g} s, rejoined: {kr.get('rejoined')}"
            if not kr["remaining_graph_connected"]:
                txt += f"; remaining graph DISCONNECTED: {kr['remaining_components']}"
            rows.append((f"agent {kr['agent']}", txt))
    rows += param_rows(s)
    return rows


def timing_rows(rt: dict[str, Any]) -> list[tuple[str, str]]:
    """The table's jitter and latency rows: the summary's percentiles, pooled over every
    process's samples (``timing.npz``; :mod:`fta_hil.fleet.timing`), and saying so."""
    from fta_hil.core.metrics import pooled_label

    procs = int(rt.get("processes", 1))
    return [(label, f"{rt[f'{key}_p50_s'] * 1e3:.3f} / {rt[f'{key}_p99_s'] * 1e3:.3f} ms, "
                    + pooled_label(int(rt.get(f"{key}_samples", 0)), procs))
            for label, key in (("jitter p50/p99", "jitter"),
                               ("att->cmd latency p50/p99", "latency"))]
def view_text(v: dict[str, Any]) -> str:
    """The table's row for the run's view (summary ``view``): what recorded the MCAP, frames."""
    where = v.get("mcap") or "no MCAP"
    if not v.get("live"):
        return (f"{v['frames']} frames at {v['rate_hz']:g} Hz from the trajectory, written in "
                f"{v['write_s']:.3f} s: {where}")
    if v.get("error"):
        return f"live view FAILED ({v['error'].splitlines()[0]}); the run is unaffected"
    return (f"live at {v['url'] or 'no server'}: {v.get('frames', 0)} frames from "
            f"{v.get('vehicles', 0)} vehicles, {v.get('cpu_s', 0.0):.2f} s CPU: {where}")


def theorem_text(s: dict[str, Any]) -> str:
    """The verdict for the parameters in force at the end, and since when they were."""
    th = s["theorem"]
    if not th["changed"]:
        return str(th["final"]["summary"])
    fin = th["final"]
    return (f"{fin['summary']} (the parameters at the end, from {fin['valid_from_s']:.4g} s, "
            f"tick {fin['valid_from_tick']})")


#: at most this many parameter changes get a row of the table (all are in summary.json)
MAX_CHANGE_ROWS = 20


def param_rows(s: dict[str, Any]) -> list[tuple[str, str]]:
    """The table's rows for the parameters changed during the run: the verdict from the
    initial parameters and until when it held, the bound for the run, each change (time, first
    tick in force, vehicle, name, old -> new, sender, link) and the refusals per vehicle."""
    rows: list[tuple[str, str]] = []
    th = s["theorem"]
    if th["changed"]:
        ini, rb = th["initial"], th["run_bound"]
        rows.append(("theorem, initial", f"{ini['summary']} (the spec's parameters, until "
                                         f"{ini['valid_until_s']:.4g} s, tick {ini['valid_until_tick']})"))
        rows.append(("bound for the run", "none" if rb is None else f"T <= {rb:.4g} s"))

    def who(c: dict[str, Any]) -> str:
        return f"vehicle {c['sysid']}" + (f" (network {c['network']})" if c["network"] else "")

    changes = s["param_changes"]
    for c in changes[:MAX_CHANGE_ROWS]:
        rows.append(("param change",
                     f"{c['t_s']:.4g} s (tick {c['tick']}): {who(c)} {c['name']} {c['old']:.6g} -> "
                     f"{c['new']:.6g} from {c['sender_sysid']}/{c['sender_compid']} on {c['link']}"
                     + ("" if c["alters_theorem"] else " (theorem unchanged)")))
    if len(changes) > MAX_CHANGE_ROWS:
        rows.append(("param change", f"... and {len(changes) - MAX_CHANGE_ROWS} more "
                                     "(summary.json: param_changes)"))
    if s["param_refusals"]:
        rows.append(("params refused", ", ".join(f"{who(r)}: {r['refused']}"
                                                 for r in s["param_refusals"])))
    return rows


def signing_key_file(path: Path | None) -> str | None:
    """``--signing-key FILE`` checked now (a bad file is one clear error naming it, its size and
    what is allowed), as the absolute path the workers read."""
    if path is None:
        return None
    from bridge.mavlink.signing import SigningKeyError, load_key_file

    try:
        load_key_file(path)
    except SigningKeyError as e:
        raise ConfigError("--signing-key", str(path), e.allowed, e.problem) from None
    return str(path.resolve())


def reparse(parser: argparse.ArgumentParser, argv: Sequence[str] | None,
            a: argparse.Namespace) -> argparse.Namespace:
    """With ``--spec FILE``: the TOML file's values become the defaults, and the command line
    is parsed again so that flags given on it override them."""
    if a.spec is None:
        return a
    fp = subparser(parser, "fleet")
    fp.set_defaults(**load_fleet_toml(a.spec, fp))
    return parser.parse_args(argv)
