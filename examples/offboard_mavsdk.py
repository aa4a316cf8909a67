#!/usr/bin/env python3
"""Your own offboard controller with MAVSDK-Python 4 (``pip install mavsdk``), written as for
PX4 SITL: fly one agent of a fleet at a constant body rate and read its attitude back.

Start a fleet whose agent ``I`` has no controller of its own (``--external I``), then this
program for that agent::

    fta-hil fleet --external 0 --mode realtime --duration 6 --no-plots --out runs/sdk &
    python examples/offboard_mavsdk.py --agent 0

It does what an offboard program does with a PX4 SITL vehicle: listens where PX4 SITL's
offboard API sends (``udpin://127.0.0.1:14540+I``; ``--port-offset`` as the fleet's), waits for
the vehicle (system ``I + 1``), sets an initial zero-rate setpoint (MAVSDK refuses
``Offboard.start()`` before one), arms it (``Action.arm()``), starts offboard
(``Offboard.start()``: PX4's OFFBOARD mode), commands the body rates ``--rates ROLL PITCH YAW``
(``Offboard.set_attitude_rate(AttitudeRate(...))``: MAVSDK's units are **degrees per second**,
body frame FRD; it sends them in rad/s, streaming at 20 Hz), measures the body rate the
vehicle turns at from its attitude quaternions (Telemetry) over ``--fly`` seconds, and prints
what it saw. Then, by ``--then``:

- ``stop`` (the default): ``Offboard.stop()``, which puts the vehicle in Hold (zero rates), and
  ``Action.disarm()``;
- ``vanish``: it exits without a word, as a crashed program would: the setpoint stream stops,
  and after COM_OF_LOSS_T (1 s) the vehicle's offboard-loss failsafe takes it to Hold with zero
  rates (a STATUSTEXT says so).

Real time only (``--mode realtime``): MAVSDK stamps its setpoints with its own
``time_boot_ms`` (its host's clock), never with the sample's, so a lockstep fleet, which waits
for the answer stamped with each sample's time, never gets one and stops after
``--external-timeout``; this program then says so.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import time
from collections.abc import Callable

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk, System
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import AttitudeRate, OffboardAsync
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync

OFFBOARD_BASE = 14540  # PX4 SITL: instance I's offboard API port is 14540 + I


def _mul(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, float, float, float]:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


def body_rate(q0: tuple[float, ...], q1: tuple[float, ...], dt: float) -> tuple[float, float, float]:
    """The constant body rate (rad/s, FRD) that turns attitude ``q0`` into ``q1`` (unit
    quaternions body -> NED, w first) in ``dt`` s: ``log(conj(q0) q1) / dt``."""
    w, x, y, z = _mul((q0[0], -q0[1], -q0[2], -q0[3]), q1)
    if w < 0:  # the shorter way round
        w, x, y, z = -w, -x, -y, -z
    s = math.sqrt(x * x + y * y + z * z)
    k = 2.0 * math.atan2(s, w) / s if s > 0 else 2.0
    return (k * x / dt, k * y / dt, k * z / dt)


async def wait_for_vehicle(mavsdk: Mavsdk, sysid: int) -> System:
    """The connected autopilot of system ``sysid`` (MAVSDK finds it by its HEARTBEAT)."""
    while True:
        for s in await mavsdk.get_systems():
            if (await s.get_system_id() == sysid and await s.is_connected()
                    and await s.has_autopilot()):
                return s
        await asyncio.sleep(0.05)


async def until_mode(telemetry: TelemetryAsync, ok: Callable[[FlightMode], bool],
                     timeout: float = 2.5) -> FlightMode:
    """The flight mode, once ``ok`` (or whatever it is after ``timeout`` s): MAVSDK reads it
    from the vehicle's HEARTBEAT, which comes once a second."""
    deadline = time.monotonic() + timeout
    while not ok(mode := await telemetry.flight_mode()) and time.monotonic() < deadline:
        await asyncio.sleep(0.05)
    return mode


async def fly(args: argparse.Namespace) -> None:
    sysid = args.agent + 1  # PX4 multi-vehicle SITL: instance I is system I + 1
    url = f"udpin://127.0.0.1:{OFFBOARD_BASE + args.port_offset + args.agent}"  # loopback only
    who = f"agent {args.agent}"
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as mavsdk:
        t0 = time.monotonic()
        await mavsdk.add_any_connection(url)
        system = await asyncio.wait_for(wait_for_vehicle(mavsdk, sysid), args.timeout)
        print(f"{who}: system {sysid} on {url}, found in {time.monotonic() - t0:.2f} s", flush=True)
        action, offboard, telemetry = ActionAsync(system), OffboardAsync(system), TelemetryAsync(system)

        # every attitude sample, (time_boot_ms in s, quaternion): the vehicle's own clock
        samples: list[tuple[float, tuple[float, float, float, float]]] = []

        async def record() -> None:
            async for q in telemetry.subscribe_attitude_quaternion():
                samples.append((q.timestamp_us / 1e6, (q.w, q.x, q.y, q.z)))

        recorder = asyncio.create_task(record())

        await offboard.set_attitude_rate(AttitudeRate(0.0, 0.0, 0.0, args.thrust))  # initial
        t1 = time.monotonic()
        await action.arm()
        t2 = time.monotonic()
        await offboard.start()
        t3 = time.monotonic()
        print(f"{who}: arm() in {t2 - t1:.3f} s, offboard start() in {t3 - t2:.3f} s", flush=True)
        roll, pitch, yaw = args.rates
        await offboard.set_attitude_rate(AttitudeRate(roll, pitch, yaw, args.thrust))  # deg/s

        await asyncio.sleep(args.settle)  # the new setpoint in force (streamed at 20 Hz)
        n0 = len(samples)
        await asyncio.sleep(args.fly)
        window = samples[n0:]
        if len(window) < 2:
            raise SystemExit(f"{who}: {len(window)} attitude samples in {args.fly} s: is the "
                             f"fleet still running?")
        (ta, qa), (tb, qb) = window[0], window[-1]
        if tb <= ta:  # the same sample again and again: a lockstep fleet waiting for an answer
            raise SystemExit(f"{who}: the vehicle's time_boot_ms stayed at {ta:.2f} s for "
                             f"{args.fly} s: a lockstep fleet waits for setpoints stamped with "
                             f"its samples' time, which MAVSDK does not send; run the fleet "
                             f"with --mode realtime")
        meas = [math.degrees(v) for v in body_rate(qa, qb, tb - ta)]
        print(f"{who}: commanded body rate (deg/s): roll {roll:+.2f} pitch {pitch:+.2f} "
              f"yaw {yaw:+.2f}", flush=True)
        print(f"{who}: measured body rate (deg/s):  roll {meas[0]:+.2f} pitch {meas[1]:+.2f} "
              f"yaw {meas[2]:+.2f} (attitude from t = {ta:.2f} to {tb:.2f} s, "
              f"{len(window)} samples)", flush=True)
        # the mode and arming state come with the vehicle's HEARTBEAT (1 Hz): by now one has
        # come since start()
        mode = await until_mode(telemetry, lambda m: m == FlightMode.OFFBOARD)
        print(f"{who}: flight mode {mode.name}, armed {await telemetry.armed()}", flush=True)

        if args.then == "stop":
            await offboard.stop()  # PX4: Hold, zero rates
            await action.disarm()
            mode = await until_mode(telemetry, lambda m: m != FlightMode.OFFBOARD)
            print(f"{who}: offboard stopped: flight mode {mode.name}, armed "
                  f"{await telemetry.armed()}", flush=True)
        else:
            print(f"{who}: leaving without Offboard.stop(): the vehicle falls back to Hold after "
                  f"COM_OF_LOSS_T", flush=True)
        recorder.cancel()


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--agent", type=int, default=0, help="the fleet's agent I (system I + 1, "
                   "offboard port 14540 + I; default 0)")
    p.add_argument("--port-offset", type=int, default=0, help="the fleet's --port-offset")
    p.add_argument("--rates", type=float, nargs=3, default=(10.0, -20.0, 30.0),
                   metavar=("ROLL", "PITCH", "YAW"),
                   help="body rates to fly, in deg/s (MAVSDK's unit; default 10 -20 30)")
    p.add_argument("--thrust", type=float, default=0.5, help="thrust 0..1 (the plant ignores it)")
    p.add_argument("--fly", type=float, default=1.0, help="seconds to measure the rate over")
    p.add_argument("--settle", type=float, default=0.2,
                   help="seconds between commanding the rates and measuring them")
    p.add_argument("--then", choices=("stop", "vanish"), default="stop",
                   help="stop: Offboard.stop() and disarm; vanish: exit with the vehicle in "
                   "OFFBOARD (its offboard-loss failsafe takes over)")
    p.add_argument("--timeout", type=float, default=20.0, help="seconds to wait for the vehicle")
    asyncio.run(fly(p.parse_args(argv)))


if __name__ == "__main__":
    main()
