"""``fta-hil bench faults``: what message loss, delay and a crashed agent cost a real-time fleet.

One fleet (a ring of 6 agents, agent 0 Lipschitz, the others on sign, implicit discretisation,
100 Hz, real time on the Zenoh mesh with 2 workers), run side by side: clean, with 20 % of the
mesh states lost, with 20 ms of added delay, with both, and with agent 3 SIGKILLed at 1 s and
restarted at 2.5 s. Reported: the convergence time T (first time the disagreement stays below
the tolerance 20 g h), its ratio to the clean run's, the final disagreement, and for the kill how
many control periods its neighbours took to drop it and whether it rejoined. The CPython
reference loop of :mod:`fta_hil.bench.floor`, timed in the same run, says how fast the machine was
(deadline misses depend on it).
"""

from __future__ import annotations

import math
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from fta_hil.bench.floor import reference_loop, reference_text
from fta_hil.core.graphs import Graph
from fta_hil.core.protocols import Discretisation, Protocol
from fta_hil.core.scenarios import Scenario, random_rotvecs
from fta_hil.fleet.fault_plan import Faults, Kill
from fta_hil.fleet.launch import run_fleet
from fta_hil.fleet.spec import PortPlan, spec_from_scenario
from fta_hil.progress import track

__all__ = ["run_bench_faults"]


def _run(faults: Faults, n: int, duration: float, seed: int) -> dict[str, Any]:
    g = Graph.ring(n)
    p = Protocol.protocol1(n, lipschitz_agents=[0]).with_discretisation(Discretisation("implicit"))
    x0 = random_rotvecs(n, 0.6 * math.pi, np.random.default_rng(seed))
    sc = Scenario("bench-faults", f"ring of {n}", g, p, x0, 0.01, duration, "finite-time")
    spec = spec_from_scenario(sc, mode="realtime", transport="zenoh", ports=PortPlan.free(n),
                              protocol=p, tlog=False, faults=faults.to_dict())
    with tempfile.TemporaryDirectory() as d:
        s = run_fleet(spec, Path(d), workers=2).summary
    return s


def run_bench_faults(*, quick: bool = False, out: Callable[[str], None] = print,
                     seed: int = 0) -> dict[str, Any]:
    n = 6
    duration = 5.0 if quick else 6.0  # quick: a restart slowed by a loaded machine still rejoins
    cases: list[tuple[str, Faults]] = [
        ("clean", Faults()),
        ("drop 20 %", Faults(drop=0.2, seed=seed)),
        ("delay 20 ms", Faults(delay=0.02, seed=seed)),
        ("drop 20 % + delay 20 ms", Faults(drop=0.2, delay=0.02, seed=seed)),
        ("agent 3 killed 1 s, back 2.5 s", Faults(kills=(Kill(3, 1.0, 2.5),))),
    ]
    if quick:  # the clean run and the kill (the mesh's loss and delay: tests/fta_hil/fleet)
        cases = [cases[0], cases[4]]
    ref = reference_loop()
    out(reference_text(ref))
    out(f"real-time fleet, ring of {n}, 100 Hz, zenoh, 2 workers (+1 process per killed agent)")
    out(f"  {'case':32s} {'T (s)':>7} {'T/T_clean':>9} {'final dis. (rad)':>17}  notes")
    rows = []
    t_clean = None
    for name, f in track(cases, "bench faults: runs", describe=lambda c: c[0]):
        s = _run(f, n, duration, seed)
        T = s["convergence_time"]
        if name == "clean":
            t_clean = T
        ratio = (T / t_clean) if (T is not None and t_clean) else math.nan
        note = ""
        fr = s.get("faults")
        if fr:
            if fr["mesh_seen"]:
                note = f"lost {fr['mesh_dropped']}/{fr['mesh_seen']} states"
            for k in fr["kills"]:
                note = (f"neighbours dropped it after <= {k['max_noticed_after_periods']:.2f} "
                        f"periods; rejoined: {k.get('rejoined')}")
        rt = s["realtime"]
        note += f"; misses {100 * rt['miss_fraction']:.2f} %"
        out(f"  {name:32s} {('-' if T is None else f'{T:7.2f}'):>7} {ratio:9.2f} "
            f"{s['final_disagreement']:17.3e}  {note}")
        rows.append({"case": name, "convergence_time": T, "ratio_to_clean": ratio,
                     "final_disagreement": s["final_disagreement"], "faults": fr,
                     "miss_fraction": rt["miss_fraction"]})
    return {"n": n, "duration": duration, "rows": rows, "reference_loop": ref}
