"""`fta-hil view`: a live Foxglove view of a fleet, read as a ground station reads it."""

from __future__ import annotations

import argparse
import json
import signal
import sys
from pathlib import Path
from types import FrameType

from bridge.net import check_host, is_loopback
from fta_hil.cli.args import int_in, positive_float
from fta_hil.errors import ConfigError
from fta_hil.view.plan import (
    DEFAULT_PORT,
    DEFAULT_RATE_HZ,
    check_forward,
    check_mcap_path,
    check_rate,
    check_server_port,
)

__all__ = ["add_parser", "run"]


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """The command's options."""
    v = sub.add_parser(
        "view", help="live Foxglove view of a fleet (its ground-station port), with an MCAP",
        description="Bind a fleet's ground-station port(s) on 127.0.0.1 as a ground station does, "
        "ask every vehicle heard for ATTITUDE_QUATERNION and ATTITUDE_TARGET at --rate, and serve "
        "what arrives on a Foxglove WebSocket at ws://127.0.0.1:--port (frames world -> agent_i, "
        "the scene, disagreement, V, rate commands, the theorem's verdict; docs/live.md). Works "
        "for a fleet it did not start; `fta-hil fleet --live` starts one itself. Runs until "
        "Ctrl-C or --duration.")
    v.add_argument("--spec", type=Path, help="the fleet: its TOML spec, the JSON of fleet "
                   "--write-spec, or a run folder (spec.json); gives the graph (edges, V) and the "
                   "verdict. Without it: frames only, of --agents vehicles")
    v.add_argument("--agents", type=int_in("--agents", 1, 254 * 16),
                   help="without --spec: how many vehicles to show (agent i = system i+1 of "
                   "network i // 254)")
    v.add_argument("--gcs-port", type=int_in("--gcs-port", 1024, 65535),
                   help="the fleet's ground-station port (and the next ones for fleets of more "
                   "than 254 vehicles); default the spec's, else 14550")
    v.add_argument("--listen", metavar="HOST", default="127.0.0.1",
                   help="the address the ground-station port(s) are bound on (default "
                   "127.0.0.1): to watch a fleet on another host, this host's unicast address "
                   "(or 0.0.0.0, every interface), the fleet started with --gcs-host naming it "
                   "(docs/hosts.md)")
    v.add_argument("--port", type=int_in("--port", 0, 65535), default=DEFAULT_PORT,
                   help=f"Foxglove WebSocket port on 127.0.0.1 (default {DEFAULT_PORT}; 0: any "
                   "free one)")
    v.add_argument("--no-server", action="store_true", help="no WebSocket server (record only)")
    v.add_argument("--rate", type=positive_float("--rate"), default=DEFAULT_RATE_HZ,
                   help=f"frames per simulated second, and the stream rate asked of the "
                   f"vehicles (default {DEFAULT_RATE_HZ:g} Hz)")
    v.add_argument("--mcap", type=Path, help="also record what arrives to this MCAP file")
    v.add_argument("--signing-key", type=Path, metavar="FILE",
                   help="a signed fleet's key (as fleet --signing-key): the view signs its "
                   "requests and takes only frames signed with it (default: the spec's key)")
    v.add_argument("--forward", type=int_in("--forward", 1024, 65535), metavar="PORT",
                   help="relay the fleet to a ground station on 127.0.0.1:PORT (PORT+1 for "
                   "the second 254 vehicles, ...) and what it sends back to the vehicles, as a "
                   "MAVLink router would: QGroundControl listening there (a UDP link on PORT) "
                   "sees the fleet while the view runs")
    v.add_argument("--duration", type=positive_float("--duration"),
                   help="stop after this many wall seconds (default: at Ctrl-C)")
    v.add_argument("--ready-file", type=Path, help="once listening, write the server's URL "
                   "(JSON) to this file (how fta-hil fleet --live knows the view is up)")
    v.add_argument("--sched", choices=("idle", "normal"), default="idle",
                   help="idle (the default, Linux SCHED_IDLE): the view runs only on CPU time "
                   "nothing else wants, so a real-time fleet's workers always come first and a "
                   "view on a saturated host lags (and may lose samples) instead; normal: the "
                   "usual scheduling, lowered by --nice")
    v.add_argument("--nice", type=int_in("--nice", 0, 19), default=10,
                   help="--sched normal: lower the view's priority by this much (default 10)")
    v.add_argument("--stats", type=Path, help="write the view's figures (JSON) here at the end")
    v.add_argument("--die-with-parent", type=int, metavar="PID", help="Linux: stop (finishing "
                   "the MCAP) when process PID, the launcher that started the view, dies")


class _Stop:
    """SIGTERM or SIGINT: finish the recording and exit (the launcher stops a view by SIGTERM)."""

    def __init__(self) -> None:
        self.flag = False
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, self._on)

    def _on(self, signum: int, frame: FrameType | None) -> None:
        self.flag = True

    def __call__(self) -> bool:
        return self.flag


def _deprioritise(sched: str, nice: int) -> None:
    """The view's share of the CPU: SCHED_IDLE (``sched == "idle"``, where the system has it),
    else ``nice`` steps lower."""
    import os

    if sched == "idle" and hasattr(os, "SCHED_IDLE"):
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    elif nice:
        os.nice(nice)


def run(a: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from fta_hil.fleet.spec import SYSIDS_PER_NETWORK, PortPlan, networks_for
    from fta_hil.view.channels import ViewModel

    if a.die_with_parent is not None:
        from fta_hil.fleet.process import _die_with_parent

        _die_with_parent(a.die_with_parent)
    rate = check_rate(a.rate, "--rate")
    if a.spec is not None:
        from fta_hil.cli.fleet import fleet_spec_from_file
        from fta_hil.fleet.live import view_model

        spec = fleet_spec_from_file(a.spec)
        n = spec.n
        model = view_model(spec)
        gcs = a.gcs_port if a.gcs_port is not None else spec.ports.gcs_port
    elif a.agents is not None:
        n = a.agents
        model = ViewModel.frames_only(n, 0.0)
        gcs = a.gcs_port if a.gcs_port is not None else PortPlan().gcs_port
    else:
        raise ConfigError("--spec/--agents", None, "a fleet spec (--spec) or its size (--agents)")
    ports = PortPlan(gcs_port=gcs).gcs_ports(n)
    if ports[-1] > 65535:
        raise ConfigError("--gcs-port", gcs, f"1024 .. {65535 - networks_for(n) + 1} for {n} "
                          "vehicles (one port per 254)")
    if a.forward is not None:
        check_forward(a.forward, ports, "--forward")

    def agent_of(network: int, sysid: int) -> int | None:
        return network * SYSIDS_PER_NETWORK + sysid - 1 if 1 <= sysid <= SYSIDS_PER_NETWORK else None

    try:
        listen = check_host("--listen", a.listen, unspecified=True)
    except ValueError as e:
        raise ConfigError("--listen", a.listen, "a unicast IPv4 or IPv6 literal of this host "
                          "(default 127.0.0.1), or 0.0.0.0 / :: (every interface)",
                          str(e).split("; allowed")[0].split(" is ", 1)[-1]) from None
    if not is_loopback(listen):
        print(f"note: --listen {listen} is not loopback: this view hears vehicles off this "
              "machine", file=sys.stderr, flush=True)
    if a.mcap is not None:  # the sinks' values first: nothing is bound before they are good
        check_mcap_path(a.mcap, "--mcap")
    if not a.no_server:
        check_server_port(a.port, "--port")
    from fta_hil.view.live import MavlinkSource, run_live
    from fta_hil.view.sink import ViewSink

    key_file = a.signing_key
    if key_file is None and a.spec is not None and spec.signing_key_file is not None:
        key_file = Path(spec.signing_key_file)
    key = None
    if key_file is not None:
        from bridge.mavlink.signing import load_key_file
        from fta_hil.cli.fleet import signing_key_file

        key = load_key_file(signing_key_file(key_file) or "")
    with MavlinkSource(ports, n, rate=rate, agent_of=agent_of, signing_key=key,
                       forward=a.forward, host=listen) as source, \
            ViewSink(model, mcap=a.mcap, port=None if a.no_server else a.port) as sink:
        where = ", ".join(f"udp {listen}:{p}" for p in ports)
        print(f"listening for {n} vehicles on {where} (the ground-station port: a ground "
              "station cannot bind it too)", flush=True)
        if sink.url is not None:
            print(f"Foxglove: open a connection (Foxglove WebSocket) to {sink.url}; layout: "
                  "docs/foxglove-layout.json", flush=True)
        if a.forward is not None:
            print(f"relaying the fleet to a ground station on udp 127.0.0.1:{a.forward}"
                  + (f" .. {a.forward + len(ports) - 1}" if len(ports) > 1 else ""), flush=True)
        if a.mcap is not None:
            print(f"recording to {a.mcap}", flush=True)
        stop = _Stop()  # from here on, SIGTERM and Ctrl-C finish the recording
        _deprioritise(a.sched, a.nice)
        if a.ready_file is not None:
            tmp = a.ready_file.with_suffix(".tmp")
            tmp.write_text(json.dumps({"url": sink.url}))
            tmp.replace(a.ready_file)
        figs = run_live(source, sink, stop=stop, duration=a.duration)
        figs["url"] = sink.url
        figs["mcap"] = None if a.mcap is None else str(a.mcap)
    if a.stats is not None:
        a.stats.write_text(json.dumps(figs, indent=2) + "\n")
    print(f"view: {figs['frames']} frames from {figs['vehicles']} vehicles, "
          f"{figs['datagrams']} datagrams, {figs['cpu_s']:.2f} s CPU in {figs['wall_s']:.2f} s",
          file=sys.stderr if a.ready_file is not None else sys.stdout, flush=True)
    return 0
