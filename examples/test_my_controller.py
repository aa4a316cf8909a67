"""A test of your own against a virtual fleet, with the fixtures of ``fta_hil.pytest_plugin``
(installed with fta-hil: pytest loads them by itself). Copy it next to your tests and run
``pytest test_my_controller.py``; on a machine with a vcan interface, the same test runs on it:
``pytest test_my_controller.py --fta-can-interface socketcan --fta-can-channel vcan0``.

The fleet runs in lockstep paced at wall-clock time (speed factor 1), so a ground station can act
on it mid-run: here it halves one vehicle's gain over PARAM, and the test checks that the fleet
still converged within Theorem 1's bound for the parameters in force, that the change is
recorded, and that the vehicles' states were on the CAN bus.
"""

import struct
import time

from bridge.mesh.can_bus import KIND_STATE, PREFIX


def test_halving_a_gain_mid_run_still_converges(fta_fleet, fta_can_bus):
    run = fta_fleet(agents=4, graph="ring", init_angle=1.0, transport="can", duration=2, speed_factor=1,
                    no_plots=True, no_tlog=True)
    # the ground station (pymavlink) sees every vehicle; vehicle 2 (agent 1) takes FTA_GAIN 0.5
    reply = run.param_set(1, "FTA_GAIN", 0.5)
    assert reply.param_value == 0.5

    # the CAN mesh: state frames (kind 0) of every agent, 3 x int16 of pi/32767 rad each
    senders, deadline = set(), time.monotonic() + 10
    while senders != {0, 1, 2, 3} and time.monotonic() < deadline:
        frame = fta_can_bus.recv(timeout=1.0)
        if frame is None or frame.arbitration_id >> 20 != PREFIX:
            continue
        if (frame.arbitration_id >> 16) & 0xF == KIND_STATE:
            *counts, _tick, _tail = struct.unpack("<hhhBB", frame.data)
            assert all(abs(c) <= 32767 for c in counts)
            senders.add(frame.arbitration_id & 0xFF)
    assert senders == {0, 1, 2, 3}

    s = run.wait(timeout=60)
    changes = [(c["agent"], c["name"], c["old"], c["new"]) for c in s["param_changes"]]
    assert changes == [(1, "FTA_GAIN", 1.0, 0.5)]
    assert s["theorem"]["final"]["gain"] == 0.5  # the verdict for the gains at the end
    assert s["convergence_time"] is not None  # converged within the tolerance
    assert s["within_bound"] is True  # and within Theorem 1's bound for the run
    assert s["equal_to_reference"] is True  # lockstep: bit for bit the in-process reference
    assert (run.out / "trajectory.npz").exists()
