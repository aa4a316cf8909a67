"""The paper's two distributed protocols, vectorised over agents.

Protocol 1 (direction-preserving):  ``omega_i = f_i( sum_j a_ij (x_j - x_i) )`` where ``f_i`` is

* ``sign``      ``g_i * u / |u|`` (and ``0`` at ``u = 0``): the paper's direction-preserving signum,
  scaled to a rate of ``g_i`` rad/s;
* ``linear``    ``k_i * u`` (``k_i`` in 1/s): a Lipschitz, direction-preserving map (agent in ``I_c``);
* ``saturated`` ``k_i * u * min(1, w_max_i / (k_i |u|))``: linear up to a rate limit ``w_max_i``
  rad/s, also Lipschitz and direction preserving (agent in ``I_c``).

Protocol 2 (component-wise): ``omega_i = g_i * sum_j a_ij sign_c(x_j - x_i)``, each component in
``{-1, 0, 1}`` per edge, so ``omega_i`` takes finitely many values.

With unit gains these are exactly the paper's laws (the paper sets ``a_ij = 1``).

``sign(0)``: the law returns 0, as the paper defines it. For the all-sign Example 1 the Filippov
inclusion also admits a common drift at consensus (sliding consensus); ``sign_zero="radial"`` selects
that solution explicitly (``g_i * x_i / |x_i|`` whenever ``|u_i| <= zero_tol``) so it can be shown.
It is a demonstration switch of the simulator only; the firmware never picks a fixed direction.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Literal, cast

import numpy as np
from numpy.typing import NDArray

from firmware_model import laws as fw
from fta_hil.core.graphs import Graph
from fta_hil.errors import ConfigError

__all__ = [
    "DISC_KINDS",
    "LAW_KINDS",
    "LIPSCHITZ_KINDS",
    "PROTOCOL_NUMBERS",
    "QUANT_KINDS",
    "Actuator",
    "AgentLaw",
    "Discretisation",
    "Protocol",
    "apply_actuator",
    "compute_rates",
    "neighbour_sums",
]

# The names and codes of protocols, laws, discretisations and quantisers are those of the law
# tables (``firmware_model.laws``); the Literal types below spell the same names for the type
# checker (tests/test_laws.py keeps them equal to the tables).
ProtocolNumber = Literal[1, 2]
LawKind = Literal["sign", "linear", "saturated"]
PROTOCOL_NUMBERS: tuple[int, ...] = fw.codes(fw.PROTOCOLS)
LAW_KINDS = cast("tuple[LawKind, ...]", fw.names(fw.LAWS))
_LAW_CODE = {name: fw.code(fw.LAWS, name) for name in LAW_KINDS}
_LIPSCHITZ = frozenset(name for name in LAW_KINDS if fw.flag(fw.LAWS, name, fw.LIPSCHITZ))
#: The maps of agents in ``I_c``.
LIPSCHITZ_KINDS: tuple[LawKind, ...] = tuple(name for name in LAW_KINDS if name in _LIPSCHITZ)
Array = NDArray[np.float64]


def _pos(name: str, v: float) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
        raise ConfigError(name, v, "a finite number > 0")
    return float(v)


@dataclass(frozen=True)
class AgentLaw:
    """The map ``f_i`` of one agent under protocol 1.

    ``gain``: for ``sign`` the rate magnitude ``g_i`` (rad/s); for ``linear`` / ``saturated``
    the slope ``k_i`` (1/s). ``limit``: rate limit of ``saturated`` (rad/s).
    """

    kind: LawKind = "sign"
    gain: float = 1.0
    limit: float = math.inf

    def __post_init__(self) -> None:
        if self.kind not in LAW_KINDS:
            raise ConfigError("law.kind", self.kind, " | ".join(LAW_KINDS))
        _pos("law.gain", self.gain)
        if self.kind == "saturated":
            _pos("law.limit", self.limit)
        elif not (self.limit == math.inf or (math.isfinite(self.limit) and self.limit > 0)):
            raise ConfigError("law.limit", self.limit, "a finite number > 0 or inf")

    @property
    def lipschitz(self) -> bool:
        """True when this agent belongs to ``I_c`` (Assumption 1 (i))."""
        return self.kind in _LIPSCHITZ


DiscKind = Literal["plain", "boundary", "implicit"]
QuantKind = Literal["none", "int16", "levels", "float32"]
DISC_KINDS = cast("tuple[DiscKind, ...]", fw.names(fw.DISCS))
QUANT_KINDS = cast("tuple[QuantKind, ...]", fw.names(fw.QUANTS))
_DISC_CODE = {name: fw.code(fw.DISCS, name) for name in DISC_KINDS}
_FULL_SCALE = frozenset(name for name in QUANT_KINDS if fw.flag(fw.QUANTS, name, fw.FULL_SCALE))


@dataclass(frozen=True)
class Discretisation:
    """How a sign agent's law is run at a fixed period ``h`` (see ``firmware_model.controller``).

    ``plain``: the paper's law held over the period (chatters with amplitude ~ ``g h``).
    ``boundary``: ``g u / max(|u|, width)`` (linear inside the layer: only asymptotic there).
    ``implicit``: inside the capture zone ``|u|/d <= capture_k g h`` the agent targets
    ``y = x + relax u/d`` on SO(3): lands on it when within ``g h``, else heads along the
    geodesic at rate ``g``; outside the zone it is the paper's law.

    ``relax = None`` (automatic) is 1 when some agent is Lipschitz (it pins the sign agents, whose
    jumps to the neighbour average then contract like a Jacobi sweep, ~0.71 per step on
    Example 2) and 1/2 otherwise (with every agent jumping all the way, a bipartite graph
    would swap its two halves for ever).
    """

    kind: DiscKind = "plain"
    width: float = 0.01
    capture_k: float = 20.0
    relax: float | None = None

    def __post_init__(self) -> None:
        if self.kind not in DISC_KINDS:
            raise ConfigError("discretisation", self.kind, " | ".join(DISC_KINDS))
        _pos("discretisation.width", self.width)
        if not (math.isfinite(self.capture_k) and self.capture_k >= 0):
            raise ConfigError("discretisation.capture_k", self.capture_k, "a finite number >= 0")
        if self.relax is not None and not (math.isfinite(self.relax) and 0 < self.relax <= 1):
            raise ConfigError("discretisation.relax", self.relax, "a number in (0, 1]")


_PLAIN = Discretisation()


@dataclass(frozen=True)
class Actuator:
    """Output stage of every controller: saturation to ``rate_max`` (rad/s, per axis, direction
    kept by scaling) and quantisation (``int16`` counts of ``rate_max``, ``levels`` per axis,
    or ``float32`` as carried by MAVLink)."""

    rate_max: float = math.inf
    quantiser: QuantKind = "none"
    levels: int = 7

    def __post_init__(self) -> None:
        if not (self.rate_max == math.inf or (math.isfinite(self.rate_max) and self.rate_max > 0)):
            raise ConfigError("actuator.rate_max", self.rate_max, "a finite number > 0 (rad/s) or inf")
        if self.quantiser not in QUANT_KINDS:
            raise ConfigError("actuator.quantiser", self.quantiser, " | ".join(QUANT_KINDS))
        if self.quantiser in _FULL_SCALE and self.rate_max == math.inf:
            raise ConfigError("actuator.rate_max", self.rate_max, "finite: it is the quantiser's full scale")
        if isinstance(self.levels, bool) or not isinstance(self.levels, int) or self.levels < 3:
            raise ConfigError("actuator.levels", self.levels, "an integer >= 3")


@dataclass(frozen=True)
class Protocol:
    """A complete control configuration for ``n`` agents.

    ``number`` selects protocol 1 (``laws`` per agent) or protocol 2 (``gains`` per agent, rad/s
    per edge and axis). ``sign_zero`` / ``zero_tol`` choose what a sign agent does when its
    neighbour sum is (numerically) zero: ``"zero"`` (the paper's sign(0) = 0) or ``"radial"``
    (the sliding-consensus selection of Example 1, simulator only).
    """

    number: ProtocolNumber
    laws: tuple[AgentLaw, ...] = ()
    gains: tuple[float, ...] = ()
    sign_zero: Literal["zero", "radial"] = "zero"
    zero_tol: float = 0.0
    discs: tuple[Discretisation, ...] = ()
    actuator: Actuator = Actuator()
    _arrays: dict[str, Array] = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        # a fresh cache per instance (dataclasses.replace would otherwise share the old one)
        object.__setattr__(self, "_arrays", {})
        if self.number not in PROTOCOL_NUMBERS:
            raise ConfigError("protocol", self.number, " or ".join(map(str, PROTOCOL_NUMBERS)))
        if self.number == 1 and not self.laws:
            raise ConfigError("protocol.laws", self.laws, "one law per agent for protocol 1")
        if self.number == 2:
            if not self.gains:
                raise ConfigError("protocol.gains", self.gains, "one gain per agent for protocol 2")
            for i, g in enumerate(self.gains):
                _pos(f"protocol.gains[{i}]", g)
        if self.sign_zero not in ("zero", "radial"):
            raise ConfigError("sign_zero", self.sign_zero, "zero | radial")
        if not (math.isfinite(self.zero_tol) and self.zero_tol >= 0):
            raise ConfigError("zero_tol", self.zero_tol, "a finite number >= 0")
        if self.discs and len(self.discs) != self.n:
            raise ConfigError("protocol.discs", len(self.discs), f"{self.n} (one per agent) or none")

    def with_discretisation(self, disc: Discretisation | Sequence[Discretisation]) -> Protocol:
        """The same protocol with one discretisation for every agent (or one per agent)."""
        discs = (disc,) * self.n if isinstance(disc, Discretisation) else tuple(disc)
        return replace(self, discs=discs, _arrays={})

    def with_actuator(self, actuator: Actuator) -> Protocol:
        return replace(self, actuator=actuator, _arrays={})

    def disc_of(self, i: int) -> Discretisation:
        return self.discs[i] if self.discs else _PLAIN

    def relax_of(self, i: int) -> float:
        """Agent ``i``'s implicit-step relaxation, with the automatic choice resolved."""
        r = self.disc_of(i).relax
        if r is not None:
            return r
        pinned = self.number == 1 and any(law.lipschitz for law in self.laws)
        return 1.0 if pinned else 0.5

    @property
    def is_plain(self) -> bool:
        """Paper's law as is: plain discretisation everywhere and an ideal actuator."""
        return all(d.kind == "plain" for d in self.discs) and self.actuator == Actuator()

    # ---------------------------------------------------------------- constructors
    @classmethod
    def protocol1(
        cls,
        n: int,
        *,
        lipschitz_agents: Sequence[int] = (),
        gain: float = 1.0,
        lipschitz_kind: LawKind = "linear",
        lipschitz_gain: float = 1.0,
        limit: float = math.inf,
        sign_zero: Literal["zero", "radial"] = "zero",
        zero_tol: float = 0.0,
    ) -> Protocol:
        """Protocol 1 with ``sign`` at gain ``gain`` everywhere except ``lipschitz_agents``."""
        if lipschitz_kind in LAW_KINDS and lipschitz_kind not in LIPSCHITZ_KINDS:
            raise ConfigError("lipschitz_kind", lipschitz_kind, " | ".join(LIPSCHITZ_KINDS))
        lip = set()
        for a in lipschitz_agents:
            if isinstance(a, bool) or not isinstance(a, (int, np.integer)) or not 0 <= a < n:
                raise ConfigError("lipschitz_agents", a, f"agent indices in [0, {n - 1}]")
            lip.add(int(a))
        laws = tuple(
            AgentLaw(lipschitz_kind, lipschitz_gain, limit) if i in lip else AgentLaw("sign", gain)
            for i in range(n)
        )
        return cls(1, laws=laws, sign_zero=sign_zero, zero_tol=zero_tol)

    @classmethod
    def protocol2(cls, n: int, *, gain: float = 1.0) -> Protocol:
        """Protocol 2 with the same per-edge gain on every agent."""
        return cls(2, gains=(float(gain),) * n)

    @classmethod
    def of_firmware(cls, params: Sequence[dict[str, float]]) -> Protocol:
        """The protocol the theory sees in a fleet's firmware parameters (one dict per agent):
        protocol 1 with the agents whose law is Lipschitz in the law table, or protocol 2; the
        smallest gain of the fleet."""
        gain = min(float(p["FTA_GAIN"]) for p in params)
        if int(params[0].get("FTA_PROTOCOL", fw.PROTO_DIRECTION)) == fw.PROTO_DIRECTION:
            lip = [i for i, p in enumerate(params) if fw.flag(
                fw.LAWS, fw.name_of(fw.LAWS, int(p.get("FTA_LAW", fw.LAW_SIGN))), fw.LIPSCHITZ)]
            return cls.protocol1(len(params), lipschitz_agents=lip, gain=gain)
        return cls.protocol2(len(params), gain=gain)

    # ---------------------------------------------------------------- properties
    @property
    def n(self) -> int:
        return len(self.laws) if self.number == 1 else len(self.gains)

    @property
    def lipschitz_agents(self) -> tuple[int, ...]:
        """The set ``I_c`` (protocol 1)."""
        return tuple(i for i, law in enumerate(self.laws) if law.lipschitz)

    def arrays(self) -> tuple[NDArray[np.int8], Array, Array]:
        """Per-agent ``(kind_code, gain, limit)`` arrays (codes of ``firmware_model.laws.LAWS``)."""
        if not self._arrays:
            _refuse_unimplemented(self)
            if self.number == 1:
                code = np.array([_LAW_CODE[law.kind] for law in self.laws], dtype=np.float64)
                gain = np.array([law.gain for law in self.laws])
                lim = np.array([law.limit for law in self.laws])
            else:
                code = np.zeros(self.n)
                gain = np.array(self.gains, dtype=np.float64)
                lim = np.full(self.n, math.inf)
            discs = [self.disc_of(i) for i in range(self.n)]
            self._arrays.update(
                code=code, gain=gain, limit=lim,
                disc=np.array([_DISC_CODE[d.kind] for d in discs]),
                width=np.array([d.width for d in discs]),
                capk=np.array([d.capture_k for d in discs]),
                relax=np.array([self.relax_of(i) for i in range(self.n)]),
            )
        return self._arrays["code"].astype(np.int8), self._arrays["gain"], self._arrays["limit"]

    def rate_bound(self, graph: Graph) -> Array:
        """Largest possible ``|omega_i|`` of the sign-type agents (rad/s), ``0`` for Lipschitz ones.

        Used to size the chattering band ``~ rate * dt`` of a discrete-time run."""
        code, gain, _ = self.arrays()
        if self.number == 2:
            return np.asarray(gain * graph.degree * math.sqrt(3.0))
        return np.where(code == fw.LAW_SIGN, gain, 0.0)

    def describe(self) -> str:
        if self.number == 2:
            g = sorted(set(self.gains))
            return f"protocol 2 (component-wise sign), gain {g[0] if len(g) == 1 else g} rad/s"
        ic = self.lipschitz_agents
        kinds = sorted({self.laws[i].kind for i in ic})
        return (
            f"protocol 1, sign on {self.n - len(ic)} agents, "
            f"Lipschitz ({', '.join(kinds) or 'none'}) on I_c = {list(ic)}"
        )

    def validate_for(self, graph: Graph) -> None:
        if self.n != graph.n:
            raise ConfigError("protocol agents", self.n, f"{graph.n} (the graph's node count)")


def neighbour_sums(graph: Graph, x: Array) -> Array:
    """``u_i = sum_j a_ij (x_j - x_i)`` for ``x`` of shape ``(n, 3)``.

    Summed per agent over its neighbours in increasing index order, term by term exactly as the
    firmware's neighbour table does, so both give the same bits."""
    return _accumulate(graph, graph.adjacency.data[:, None] * _edge_diffs(graph, x), x)


def _edge_diffs(graph: Graph, x: Array) -> Array:
    return np.asarray(x[graph.adjacency.indices] - x[graph.csr_rows])


def _accumulate(graph: Graph, terms: Array, x: Array) -> Array:
    """Per agent, ``0.0 + t_1 + t_2 + ...`` over its CSR terms in order (as the firmware sums).

    Agents are visited in decreasing degree, so the ``k``-th terms of all agents of degree
    ``> k`` are a prefix of that order (:attr:`Graph.by_degree`): total work O(edges),
    ``max degree`` numpy calls."""
    order, start, counts = graph.by_degree
    acc = np.zeros((len(order), x.shape[1]))
    for k, c in enumerate(counts):
        acc[:c] += terms[start[:c] + k]
    out = np.empty_like(acc)
    out[order] = acc
    return out


def _component_sums(graph: Graph, x: Array) -> Array:
    """``sum_j a_ij sign_c(x_j - x_i)`` accumulated in neighbour order like the firmware."""
    return _accumulate(graph, graph.adjacency.data[:, None] * np.sign(_edge_diffs(graph, x)), x)


def _round_half_away(s: Array) -> Array:
    a = np.abs(s) + 0.5
    r = a - np.fmod(a, 1.0)
    return np.where(s >= 0.0, r, -r)


def apply_actuator(actuator: Actuator, omega: Array) -> Array:
    """Saturate (per axis, by scaling the whole vector) and quantise rate commands, as the
    firmware's output stage does; non-finite rows become zero."""
    out = np.where(np.isfinite(omega).all(axis=1, keepdims=True), omega, 0.0)
    rmax = actuator.rate_max
    if rmax != math.inf:
        m = np.max(np.abs(out), axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            sc = np.where(m > rmax, rmax / m, 1.0)
        out = np.where((m > rmax)[:, None], out * sc[:, None], out)
    if actuator.quantiser == "int16":
        f = 32767.0 / rmax
        out = _round_half_away(out * f) / f
    elif actuator.quantiser == "levels":
        f = float((actuator.levels - 1) // 2) / rmax
        out = _round_half_away(out * f) / f
    elif actuator.quantiser == "float32":
        out = out.astype(np.float32).astype(np.float64)
    elif actuator.quantiser != "none":  # a quantiser of the tables with no branch here
        raise ConfigError("actuator.quantiser", actuator.quantiser,
                          "one the numpy law (fta_hil.core.protocols.apply_actuator) implements")
    return np.asarray(out)


#: The codes of the law tables (``firmware_model.laws``) that :func:`compute_rates` implements
#: (the quantisers: :func:`apply_actuator`'s branches); a protocol using any other is refused,
#: never run as another.
_IMPLEMENTED_LAWS = (fw.LAW_SIGN, fw.LAW_LINEAR, fw.LAW_SATURATED)
_IMPLEMENTED_DISCS = (fw.DISC_PLAIN, fw.DISC_BOUNDARY, fw.DISC_IMPLICIT)


def _refuse_unimplemented(protocol: Protocol) -> None:
    """ConfigError when ``protocol`` uses a law, discretisation or quantiser of the tables that
    the numpy law does not implement (a row added to ``firmware_model.laws`` before its code)."""
    where = "one the numpy law (fta_hil.core.protocols.compute_rates) implements"
    if protocol.number not in (fw.PROTO_DIRECTION, fw.PROTO_COMPONENT):
        raise ConfigError("protocol", protocol.number, where)
    if protocol.number == fw.PROTO_DIRECTION:
        for kind in sorted({law.kind for law in protocol.laws}):
            if _LAW_CODE[kind] not in _IMPLEMENTED_LAWS:
                raise ConfigError("law.kind", kind, where)
    for disc in sorted({d.kind for d in protocol.discs}):
        if _DISC_CODE[disc] not in _IMPLEMENTED_DISCS:
            raise ConfigError("discretisation", disc, where)


def compute_rates(
    protocol: Protocol,
    graph: Graph,
    x: Array,
    *,
    q: Array | None = None,
    dt: float | None = None,
) -> Array:
    """Body-rate commands ``omega`` (rad/s, body frame), shape ``(n, 3)``, for states ``x`` (rad).

    Pure function of the current states (and, for the implicit discretisation, the attitude
    quaternions ``q`` and the period ``dt``): the simulator holds it over each step, as a
    fixed-rate controller would. Mirrors ``firmware_model.controller`` operation by operation.
    """
    code, gain, limit = protocol.arrays()
    dk = protocol._arrays["disc"]
    implicit = dk == fw.DISC_IMPLICIT
    if np.any(implicit) and dt is None:
        raise ConfigError("dt", dt, "the control period (s): the implicit step needs it")
    if protocol.number == 2:
        omega = gain[:, None] * _component_sums(graph, x)
        if np.any(implicit):
            speed = gain * graph.degree * math.sqrt(3.0)
            _implicit(protocol, graph, x, q, dt, implicit, speed, neighbour_sums(graph, x), omega)
        return apply_actuator(protocol.actuator, omega)
    u = neighbour_sums(graph, x)
    nu = np.sqrt(u[:, 0] * u[:, 0] + u[:, 1] * u[:, 1] + u[:, 2] * u[:, 2])
    omega = np.empty_like(u)
    sgn = code == fw.LAW_SIGN
    if np.any(sgn):
        width = protocol._arrays["width"]
        with np.errstate(invalid="ignore", divide="ignore"):
            s_plain = np.where((nu > protocol.zero_tol) & (nu > 0.0), gain / nu, 0.0)
            s_bl = gain / np.where(nu > width, nu, width)
        s = np.where(dk == fw.DISC_BOUNDARY, s_bl, s_plain)
        unit_scaled = s[:, None] * u
        if protocol.sign_zero == "radial":
            at_zero = (nu <= protocol.zero_tol) & (dk == fw.DISC_PLAIN)
            nx = np.linalg.norm(x, axis=1)
            with np.errstate(invalid="ignore", divide="ignore"):
                radial = np.where(nx[:, None] > 0, gain[:, None] * x / nx[:, None], 0.0)
            unit_scaled = np.where(at_zero[:, None], radial, unit_scaled)
        omega[sgn] = unit_scaled[sgn]
        if np.any(implicit & sgn):
            _implicit(protocol, graph, x, q, dt, implicit & sgn, gain, u, omega)
    lin = ~sgn  # linear and saturated: _refuse_unimplemented let no other code through
    if np.any(lin):
        v = gain[lin, None] * u[lin]
        nv = np.sqrt(v[:, 0] * v[:, 0] + v[:, 1] * v[:, 1] + v[:, 2] * v[:, 2])
        with np.errstate(invalid="ignore", divide="ignore"):
            scale = limit[lin] / nv
        big = nv > limit[lin]
        v[big] = v[big] * scale[big, None]
        omega[lin] = v
    return apply_actuator(protocol.actuator, omega)


def _implicit(
    protocol: Protocol,
    graph: Graph,
    x: Array,
    q: Array | None,
    dt: float | None,
    which: NDArray[np.bool_],
    speed: Array,
    v: Array,
    omega: Array,
) -> None:
    """Overwrite ``omega`` of the agents in ``which`` that are inside their capture zone with the
    implicit SO(3) step (see :class:`Discretisation`)."""
    from fta_hil.core import so3

    assert dt is not None
    h = float(dt)
    _, gain, _ = protocol.arrays()
    d = graph.degree
    capk = protocol._arrays["capk"]
    relax = protocol._arrays["relax"]
    nv = np.sqrt(v[:, 0] * v[:, 0] + v[:, 1] * v[:, 1] + v[:, 2] * v[:, 2])
    zone = which & ~(nv > capk * gain * h * d)
    if not np.any(zone):
        return
    qq = so3.quat_exp(x, libm=True) if q is None else q
    qq = so3.quat_normalize(qq)  # the firmware renormalises the attitude it receives
    qq = np.where(qq[:, :1] < 0.0, -qq, qq)
    r = relax[zone] / d[zone]
    y = x[zone] + r[:, None] * v[zone]
    qy = so3.quat_exp(y, libm=True)
    qrel = so3.quat_mul(so3.quat_conj(qq[zone]), qy)
    e = so3.quat_log(qrel, field="implicit step", max_angle=4.0, libm=True)
    ne = np.sqrt(e[:, 0] * e[:, 0] + e[:, 1] * e[:, 1] + e[:, 2] * e[:, 2])
    sp_ = speed[zone]
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.where(ne <= sp_ * h, 1.0 / h, sp_ / ne)
    omega[zone] = s[:, None] * e
