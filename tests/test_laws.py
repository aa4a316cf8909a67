"""The law tables (``firmware_model.laws``) and one conformance suite over them.

Every protocol x protocol-1 map x discretisation x quantiser the tables hold runs, on a small
weighted graph for a few periods, through

* the numpy engine (``fta_hil.sim.engine.NumpyEngine``, the reference of the simulator),
* the numba kernels in exact mode (``fta_hil.sim.kernels.NumbaEngine(exact=True)``) where their
  scope (the paper's law as is: plain discretisation, ideal actuator) covers it, and a refusal
  (``ConfigError``) where it does not,
* the firmware controller (``firmware_model.controller``), configured here from the tables'
  columns and fed the numpy engine's attitudes, and
* the reference fleet (``fta_hil.fleet.reference``: firmware controllers and exact plants in
  closed loop, configured by ``params_for_agent``),

and all must agree bit for bit (what ``tests/fta_hil/sim/test_kernels.py`` and
``tests/fta_hil/fleet/test_reference.py`` promise). Every table entry must also change the
commands (an implementation that runs an unknown code as another would otherwise agree with
itself). The parameter list comes from the tables: a row added there fails here until every
implementation handles it.
"""

from __future__ import annotations

import functools
import math
from typing import Any, NamedTuple, get_args

import numpy as np
import pytest
from numpy.typing import NDArray

from firmware_model import laws as fw
from firmware_model import neighbours as nb
from firmware_model import params as prm
from firmware_model.controller import Controller
from fta_hil.core import protocols as pr
from fta_hil.core import so3
from fta_hil.core.graphs import Graph
from fta_hil.core.protocols import Actuator, AgentLaw, Discretisation, Protocol
from fta_hil.errors import ConfigError
from fta_hil.fleet.reference import run_reference
from fta_hil.sim.engine import NumpyEngine

Array = NDArray[np.float64]
TABLES = {"PROTOCOLS": fw.PROTOCOLS, "LAWS": fw.LAWS, "DISCS": fw.DISCS, "QUANTS": fw.QUANTS}

# The scene: 5 agents, weighted edges with a chord, close to a common attitude so that within
# STEPS periods the implicit step lands, the boundary layer is entered and the agents chatter.
N = 5
EDGES = [(0, 1), (1, 2), (2, 3), (3, 4), (4, 0), (1, 3)]
WEIGHTS = [1.0, 0.5, 2.0, 1.5, 0.75, 1.25]
H = 0.01  # control period and plant step (s)
STEPS = 30
SIGN_GAIN = 1.0  # rad/s
LIN_GAIN = 1.5  # 1/s
LIMIT = 0.05  # rad/s: binds (k |u| ~ 0.2 at the start)
RATE_MAX = 0.8  # rad/s, for quantisers with a full scale: a sign agent's command saturates at times
P2_GAIN = 0.3  # rad/s per edge and axis (not a float32: that quantiser then changes it)
WIDTH = 0.05  # rad, boundary layer


class Case(NamedTuple):
    protocol: int  # code of laws.PROTOCOLS
    law: str | None  # name in laws.LAWS (protocol 1), None otherwise
    disc: str  # name in laws.DISCS
    quant: str  # name in laws.QUANTS

    @property
    def id(self) -> str:
        return "-".join([f"p{self.protocol}", *([self.law] if self.law else []), self.disc, self.quant])


def _cases() -> list[Case]:
    out = []
    for proto in fw.codes(fw.PROTOCOLS):
        laws: tuple[str | None, ...] = fw.names(fw.LAWS) if proto == fw.PROTO_DIRECTION else (None,)
        for law in laws:
            for disc in fw.names(fw.DISCS):
                for quant in fw.names(fw.QUANTS):
                    out.append(Case(proto, law, disc, quant))
    return out


CASES = _cases()


# ---------------------------------------------------------------------- the tables themselves
@pytest.mark.parametrize("name", list(TABLES))
def test_table_rows_are_well_formed(name: str) -> None:
    table = TABLES[name]
    codes = fw.codes(table)
    assert list(codes) == list(range(codes[0], codes[0] + len(codes))), "codes contiguous, increasing"
    assert len(set(fw.names(table))) == len(table)
    width = len(table[0])
    for row, code in zip(table, codes, strict=True):
        assert len(row) == width and isinstance(row[fw.NAME], str) and row[fw.NAME]
        assert isinstance(row[fw.DOC], str) and row[fw.DOC]
        assert fw.code(table, str(row[fw.NAME])) == code
        assert fw.name_of(table, code) == row[fw.NAME]
    with pytest.raises(KeyError, match="is not one of"):
        fw.code(table, "no such entry")
    with pytest.raises(KeyError, match="is not one of"):
        fw.name_of(table, codes[-1] + 1)


def test_law_rows_name_parameters_that_exist() -> None:
    for row in fw.LAWS:
        name = str(row[fw.NAME])
        assert prm.param_index(fw.text(fw.LAWS, name, fw.GAIN_PARAM)) >= 0
        limit = fw.text(fw.LAWS, name, fw.LIMIT_PARAM)
        assert limit == "" or prm.param_index(limit) >= 0
        assert isinstance(row[fw.LIPSCHITZ], bool)
    assert not fw.flag(fw.LAWS, "sign", fw.LIPSCHITZ)  # the paper's sign agents are not in I_c


@pytest.mark.parametrize(("param", "table"), [("FTA_PROTOCOL", "PROTOCOLS"), ("FTA_LAW", "LAWS"),
                                              ("FTA_DISC", "DISCS"), ("FTA_QUANT", "QUANTS")])
def test_parameter_ranges_and_descriptions_come_from_the_tables(param: str, table: str) -> None:
    row = prm.PARAMS[prm.param_index(param)]
    codes = fw.codes(TABLES[table])
    assert (row[prm.MIN], row[prm.MAX]) == (codes[0], codes[-1])
    assert str(row[prm.DESCRIPTION]).endswith(": " + fw.describe(TABLES[table]))
    st = prm.ParamStore()
    for c in codes:
        assert st.set(param, c) == c
    for bad in (codes[0] - 1, codes[-1] + 1):
        with pytest.raises(ValueError, match="out of range"):
            st.set(param, bad)


def test_the_numpy_side_spells_the_tables_names() -> None:
    assert get_args(pr.ProtocolNumber) == fw.codes(fw.PROTOCOLS) == pr.PROTOCOL_NUMBERS
    assert get_args(pr.LawKind) == fw.names(fw.LAWS) == pr.LAW_KINDS
    assert get_args(pr.DiscKind) == fw.names(fw.DISCS) == pr.DISC_KINDS
    assert get_args(pr.QuantKind) == fw.names(fw.QUANTS) == pr.QUANT_KINDS
    assert pr.LIPSCHITZ_KINDS == tuple(n for n in fw.names(fw.LAWS) if fw.flag(fw.LAWS, n, fw.LIPSCHITZ))
    for n in fw.names(fw.LAWS):
        assert AgentLaw(n, limit=1.0).lipschitz == fw.flag(fw.LAWS, n, fw.LIPSCHITZ)
    for n in fw.names(fw.QUANTS):
        if fw.flag(fw.QUANTS, n, fw.FULL_SCALE):
            with pytest.raises(ConfigError, match="full scale"):
                Actuator(quantiser=n)  # type: ignore[arg-type]
        else:
            Actuator(quantiser=n)  # type: ignore[arg-type]


# ---------------------------------------------------------------------- one case, configured
def _graph() -> Graph:
    return Graph.from_edges(N, EDGES, WEIGHTS)


def _x0() -> Array:
    rng = np.random.default_rng(12)
    centre = rng.uniform(-0.6, 0.6, 3)
    return np.asarray(centre + rng.uniform(-0.06, 0.06, (N, 3)))


def _law_of(case: Case, i: int) -> str:
    """Protocol 1: the case's map on agents 0, 2, 4 and sign on 1, 3 (the discretisation then
    matters whatever the map)."""
    assert case.law is not None
    return case.law if i % 2 == 0 else "sign"


def _protocol(case: Case) -> Protocol:
    if case.protocol == fw.PROTO_DIRECTION:
        laws = []
        for i in range(N):
            kind = _law_of(case, i)
            gain = LIN_GAIN if fw.flag(fw.LAWS, kind, fw.LIPSCHITZ) else SIGN_GAIN
            limit = LIMIT if fw.text(fw.LAWS, kind, fw.LIMIT_PARAM) else math.inf
            laws.append(AgentLaw(kind, gain, limit))  # type: ignore[arg-type]
        p = Protocol(1, laws=tuple(laws))
    else:
        p = Protocol(case.protocol, gains=(P2_GAIN,) * N)  # type: ignore[arg-type]
    rmax = RATE_MAX if fw.flag(fw.QUANTS, case.quant, fw.FULL_SCALE) else math.inf
    return p.with_discretisation(Discretisation(case.disc, width=WIDTH)).with_actuator(  # type: ignore[arg-type]
        Actuator(rate_max=rmax, quantiser=case.quant))  # type: ignore[arg-type]


def _store(case: Case, p: Protocol, i: int) -> prm.ParamStore:
    """Agent ``i``'s firmware parameters, written here from the tables' columns (the reference
    fleet has its own mapping, ``params_for_agent``: the two must agree)."""
    over: dict[str, float] = {"FTA_PROTOCOL": case.protocol, "FTA_DISC": fw.code(fw.DISCS, case.disc),
                              "FTA_BL_WIDTH": WIDTH, "FTA_RELAX": p.relax_of(i),
                              "FTA_QUANT": fw.code(fw.QUANTS, case.quant),
                              "FTA_RATE_MAX": min(p.actuator.rate_max, 100.0),
                              "FTA_BASE_HZ": 1.0 / H}
    if case.protocol == fw.PROTO_DIRECTION:
        kind = _law_of(case, i)
        over["FTA_LAW"] = fw.code(fw.LAWS, kind)
        over[fw.text(fw.LAWS, kind, fw.GAIN_PARAM)] = p.laws[i].gain
        if fw.text(fw.LAWS, kind, fw.LIMIT_PARAM):
            over[fw.text(fw.LAWS, kind, fw.LIMIT_PARAM)] = p.laws[i].limit
    else:
        over["FTA_GAIN"] = P2_GAIN
    return prm.ParamStore(over)


# ---------------------------------------------------------------------- the implementations
class Run(NamedTuple):
    x: Array  # (STEPS + 1, N, 3) rad
    q: Array  # (STEPS + 1, N, 4)
    omega: Array  # (STEPS, N, 3) rad/s: the command held over each period


def _stepped(eng: Any) -> Run:
    """``STEPS`` steps of a simulator engine (numpy or numba): its states, attitudes, rates."""
    eng.start(H)
    xs, qs, ws = [eng.x], [eng.q], []
    for _ in range(STEPS):
        ws.append(eng.omega)
        assert eng.advance(H, 1) is None
        xs.append(eng.x)
        qs.append(eng.q)
    return Run(np.array(xs), np.array(qs), np.array(ws))


@functools.cache
def _numpy(case: Case) -> Run:
    return _stepped(NumpyEngine(_graph(), _protocol(case), so3.quat_exp(_x0(), libm=True), "so3"))


def _numba_exact(case: Case) -> Run:
    from fta_hil.sim.kernels import NumbaEngine

    return _stepped(NumbaEngine(_graph(), _protocol(case), so3.quat_exp(_x0(), libm=True),
                                exact=True))


def _firmware(case: Case, q: Array) -> tuple[Array, Array, list[Controller]]:
    """Firmware controllers fed the attitudes ``q[k]`` (and each other's ``x``) at each period:
    their own ``x`` and their commands."""
    p = _protocol(case)
    A = _graph().adjacency
    ctrls = []
    for i in range(N):
        c = Controller(i, _store(case, p, i), capacity=N)
        for k in range(A.indptr[i], A.indptr[i + 1]):
            c.add_neighbour(int(A.indices[k]), float(A.data[k]))
        ctrls.append(c)
    xs = np.empty((STEPS, N, 3))
    ws = np.empty((STEPS, N, 3))
    for k in range(STEPS):
        for i, c in enumerate(ctrls):
            assert c.set_attitude(*(float(v) for v in q[k, i]))
            xs[k, i] = c.x
        for i, c in enumerate(ctrls):
            for j in A.indices[A.indptr[i]:A.indptr[i + 1]]:
                ctrls[int(j)].table.update(i, c.x[0], c.x[1], c.x[2], k)
        for i, c in enumerate(ctrls):
            ws[k, i] = c.step(k)
    return xs, ws, ctrls


def _where(a: Array, b: Array) -> str:
    bad = np.argwhere(a != b)
    return f"{len(bad)} differing values, first at {tuple(bad[0])}: {a[tuple(bad[0])]!r} != " \
           f"{b[tuple(bad[0])]!r}" if len(bad) else "equal"


# ---------------------------------------------------------------------- conformance
@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_every_implementation_runs_the_law_bit_for_bit(case: Case) -> None:
    ref = _numpy(case)
    assert np.all(np.isfinite(ref.x)) and np.max(np.abs(ref.omega)) > 0.0

    fx, fw_omega, ctrls = _firmware(case, ref.q)
    assert np.array_equal(fx, ref.x[:-1]), "firmware x: " + _where(fx, ref.x[:-1])
    assert np.array_equal(fw_omega, ref.omega), "firmware commands: " + _where(fw_omega, ref.omega)
    assert all(c.faults == 0 and c.isolated == 0 and c.runs == STEPS for c in ctrls)

    xs, ws = run_reference(_graph(), _protocol(case), _x0(), dt=H, steps=STEPS)
    assert np.array_equal(xs, ref.x), "reference fleet x: " + _where(xs, ref.x)
    assert np.array_equal(ws, ref.omega), "reference fleet commands: " + _where(ws, ref.omega)

    if _protocol(case).is_plain:  # the kernels' scope: the paper's law as is
        nb = _numba_exact(case)
        for name in Run._fields:
            a, b = getattr(nb, name), getattr(ref, name)
            assert np.array_equal(a, b), f"numba exact {name}: " + _where(a, b)
    else:
        with pytest.raises(ConfigError, match="numba"):
            _numba_exact(case)


def _distinct(cases: list[Case]) -> None:
    runs = {c.id: _numpy(c).omega for c in cases}
    ids = list(runs)
    for a in range(len(ids)):
        for b in range(a + 1, len(ids)):
            assert not np.array_equal(runs[ids[a]], runs[ids[b]]), (
                f"{ids[a]} and {ids[b]} command the same: one of them is not implemented")


@pytest.mark.parametrize("axis", ["law", "disc", "quant"])
def test_every_table_entry_changes_the_commands(axis: str) -> None:
    """Each entry of a table does something of its own (on protocol 1 with sign agents, where
    every discretisation and quantiser applies), so none can be an alias of another."""
    base: dict[str, Any] = {"protocol": fw.PROTO_DIRECTION, "law": "sign", "disc": "plain",
                            "quant": "none"}
    names = {"law": fw.names(fw.LAWS), "disc": fw.names(fw.DISCS), "quant": fw.names(fw.QUANTS)}
    _distinct([Case(**dict(base, **{axis: n})) for n in names[axis]])
    if axis == "quant":  # quantisers also differ from each other on protocol 2
        _distinct([Case(fw.PROTO_COMPONENT, None, "plain", n) for n in names[axis]])


def test_the_scene_reaches_what_each_entry_is_about() -> None:
    """The few periods of the scene do reach the regimes the entries differ in."""
    g, x0 = _graph(), _x0()
    # the implicit step lands (a sign agent's command below its gain) ...
    imp = _numpy(Case(fw.PROTO_DIRECTION, "sign", "implicit", "none")).omega
    assert np.any(np.linalg.norm(imp, axis=2) < 0.5 * SIGN_GAIN)
    # ... the neighbour sums enter the boundary layer ...
    bl = _numpy(Case(fw.PROTO_DIRECTION, "sign", "boundary", "none"))
    u = np.array([pr.neighbour_sums(g, x) for x in bl.x])
    assert np.any(np.linalg.norm(u, axis=2) < WIDTH) and np.any(np.linalg.norm(u, axis=2) > WIDTH)
    # ... the rate limit and the actuator's full scale bind
    sat = _numpy(Case(fw.PROTO_DIRECTION, "saturated", "plain", "none")).omega
    assert np.any(np.isclose(np.linalg.norm(sat[:, 0::2], axis=2), LIMIT, rtol=1e-12))
    full = [n for n in fw.names(fw.QUANTS) if fw.flag(fw.QUANTS, n, fw.FULL_SCALE)]
    for n in full:
        _, _, ctrls = _firmware(Case(fw.PROTO_DIRECTION, "sign", "plain", n),
                                _numpy(Case(fw.PROTO_DIRECTION, "sign", "plain", n)).q)
        assert sum(c.saturated for c in ctrls) > 0, n
    assert x0.shape == (N, 3)


# ---------------------------------------------------------------------- a code without a branch
def test_a_code_without_a_branch_is_refused_never_run_as_another(monkeypatch: pytest.MonkeyPatch) -> None:
    """What a table row added before its implementation meets (simulated by forcing a value past
    the parameter check, and by hiding an implemented code from each refusal list)."""
    case = Case(fw.PROTO_DIRECTION, "linear", "plain", "none")
    q = _numpy(case).q
    _, _, ctrls = _firmware(case, q)
    st = ctrls[0].params
    st.values[prm.param_index("FTA_LAW")] = float(fw.codes(fw.LAWS)[-1] + 1)  # no such branch
    st.version += 1
    before = ctrls[0].faults
    assert list(ctrls[0].step(STEPS)) == [0.0, 0.0, 0.0] and ctrls[0].faults == before + 1
    for column in ("FTA_PROTOCOL", "FTA_DISC", "FTA_QUANT"):
        c = Controller(0, prm.ParamStore(), capacity=1)
        c.add_neighbour(1)
        assert c.set_attitude(1.0, 0.0, 0.0, 0.0) and c.table.update(1, 0.1, 0.0, 0.0, 0) == nb.ACCEPTED
        assert c.step(0)[0] != 0.0
        c.params.values[prm.param_index(column)] = 9.0
        c.params.version += 1
        assert list(c.step(1)) == [0.0, 0.0, 0.0] and c.faults == 1, column

    p = _protocol(case)
    monkeypatch.setattr(pr, "_IMPLEMENTED_LAWS", (fw.LAW_SIGN,))
    with pytest.raises(ConfigError, match=r"law\.kind"):
        pr.compute_rates(p, _graph(), _x0())
    monkeypatch.undo()
    monkeypatch.setattr(pr, "_IMPLEMENTED_DISCS", (fw.DISC_BOUNDARY,))
    with pytest.raises(ConfigError, match="discretisation"):
        pr.compute_rates(p, _graph(), _x0())
    monkeypatch.undo()
    from fta_hil.sim import kernels

    monkeypatch.setattr(kernels, "_KERNEL_LAWS", (fw.LAW_SIGN,))
    with pytest.raises(ConfigError, match="numba"):
        _numba_exact(case)


def test_the_reference_refuses_a_limit_the_firmware_map_has_not() -> None:
    """A finite limit on a Lipschitz map without a limit parameter (``linear``): the numpy law
    caps it, the firmware's map cannot, so the reference fleet says so instead of differing (a
    sign agent's limit is ignored by both)."""
    from fta_hil.fleet.reference import params_for_agent

    for kind in fw.names(fw.LAWS):
        p = Protocol(1, laws=(AgentLaw(kind, 1.0, 0.5),) * N)  # type: ignore[arg-type]
        if fw.text(fw.LAWS, kind, fw.LIMIT_PARAM):
            assert params_for_agent(p, 0, base_hz=100.0).get(
                fw.text(fw.LAWS, kind, fw.LIMIT_PARAM)) == 0.5
        elif fw.flag(fw.LAWS, kind, fw.LIPSCHITZ):
            with pytest.raises(ConfigError, match="no rate limit"):
                params_for_agent(p, 0, base_hz=100.0)
        else:
            params_for_agent(p, 0, base_hz=100.0)
