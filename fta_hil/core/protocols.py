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
from fta_hil.core import so3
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
    "RateLaw",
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
    return _sums(graph, x, False)


def _sums(graph: Graph, x: Array, component_sign: bool) -> Array:
    """``0.0 + t_1 + t_2 + ...`` per agent over its neighbours in CSR order, with
    ``t = a_ij (x_j - x_i)`` or (``component_sign``) ``a_ij sign_c(x_j - x_i)``.

    Through :attr:`Graph.neighbour_slots` when the graph has them and ``x`` is finite (the
    padding terms are exact zeros then): ``max degree + 3`` numpy calls whatever ``n``;
    otherwise CSR terms accumulated by decreasing degree (:func:`_accumulate`)."""
    slots = graph.neighbour_slots
    if slots is not None and _count(np.isfinite(x)) == x.size:
        J, W = slots
        d = x.take(J, axis=0) - x  # (K, n, 3): slot k of every agent at once (x[J], cheaper)
        t = W[:, :, None] * (np.sign(d) if component_sign else d)
        acc = 0.0 + t[0]
        for k in range(1, len(t)):
            acc += t[k]
        return np.asarray(acc)
    diffs = _edge_diffs(graph, x)
    return _accumulate(graph, graph.csr.data[:, None] * (np.sign(diffs) if component_sign
                                                                 else diffs), x)


def _count(mask: NDArray[np.bool_]) -> int:
    """How many entries of ``mask`` are true (``count_nonzero``: the cheapest test of ``any`` /
    ``all`` on the small arrays of a small fleet, a fraction of ``np.any``'s overhead)."""
    return int(np.count_nonzero(mask))


def _edge_diffs(graph: Graph, x: Array) -> Array:
    return np.asarray(x[graph.csr.indices] - x[graph.csr_rows])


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
    return _sums(graph, x, True)


def _round_half_away(s: Array) -> Array:
    a = np.abs(s) + 0.5
    r = a - np.fmod(a, 1.0)
    return np.where(s >= 0.0, r, -r)


def apply_actuator(actuator: Actuator, omega: Array) -> Array:
    """Saturate (per axis, by scaling the whole vector) and quantise rate commands, as the
    firmware's output stage does; non-finite rows become zero."""
    return _actuate(actuator, np.where(np.isfinite(omega).all(axis=1, keepdims=True), omega, 0.0))


def _actuate(actuator: Actuator, out: Array) -> Array:
    """:func:`apply_actuator` after its non-finite rows were zeroed; ``out`` (float64, owned by
    the caller) is returned itself when the actuator leaves it unchanged."""
    rmax = actuator.rate_max
    if rmax != math.inf:
        m = np.maximum.reduce(np.abs(out), axis=1)  # np.max(np.abs(out), axis=1)
        if _count(m > rmax):  # otherwise the scaling below selects ``out`` everywhere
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
    A run evaluating it step after step builds the :class:`RateLaw` once instead.
    """
    return RateLaw(protocol, graph, dt).rates(x, q)


class RateLaw:
    """:func:`compute_rates` for one protocol, graph and period, with everything that does not
    depend on the state worked out once: per-agent constants, masks, and which branches of the
    law occur at all (no boundary agent: no boundary scale; no rate limit: no saturation).

    ``rates(x, q)`` then makes the same operations on the same floats as the law always did
    (each value is computed by the expression the firmware mirrors, elementwise); what changes
    is the number of numpy calls per step, which is the whole cost for a small fleet. Every
    shortcut below is an exact one: a branch skipped is one whose result would not be selected.
    """

    def __init__(self, protocol: Protocol, graph: Graph, dt: float | None = None) -> None:
        code, gain, limit = protocol.arrays()
        arr = protocol._arrays
        dk = arr["disc"]
        implicit = dk == fw.DISC_IMPLICIT
        if np.any(implicit) and dt is None:
            raise ConfigError("dt", dt, "the control period (s): the implicit step needs it")
        self.protocol = protocol
        self.graph = graph
        self.h = 0.0 if dt is None else float(dt)
        self.gain = gain
        self.gain_col = gain[:, None]
        n = protocol.n
        if protocol.number == 2:
            sign = np.zeros(n, dtype=bool)
            self.which = implicit
            self.speed = gain * graph.degree * math.sqrt(3.0)
        else:
            sign = code == fw.LAW_SIGN
            self.which = implicit & sign
            self.speed = gain
        lin = ~sign
        self.sign, self.sign_col, self.lin = sign, sign[:, None], lin
        self.n_sign = _count(sign)
        boundary = (dk == fw.DISC_BOUNDARY) & sign
        # the boundary scale for every sign agent, for none, or a selection per agent
        self.bl_mode = ("all" if _count(boundary) == self.n_sign else
                        "none" if not _count(boundary) else "mixed")
        self.boundary = dk == fw.DISC_BOUNDARY
        self.width = arr["width"]
        self.limit = limit
        # a saturated map with a finite limit somewhere among the Lipschitz agents
        self.saturating = bool(_count(lin & (limit < math.inf)))
        self.radial = protocol.sign_zero == "radial"
        self.zero_tol = protocol.zero_tol
        self.at_zero_disc = dk == fw.DISC_PLAIN
        self.any_implicit = bool(_count(self.which))
        if self.any_implicit:
            d = graph.degree
            # the capture zone |v| <= capk g h d and the relaxation relax / d, as _implicit had them
            self.capture = arr["capk"] * gain * self.h * d
            self.rel_d = arr["relax"] / d
        self.actuator = protocol.actuator

    def rates(self, x: Array, q: Array | None = None, *, q_principal: Array | None = None
              ) -> Array:
        """The commands ``omega`` (rad/s, ``(n, 3)``, a new array) at states ``x``; ``q``: the
        attitudes for the implicit step (``None``: ``exp(x)``). ``q_principal``: optionally
        ``so3.quat_principal(q)`` when the caller has it already (the simulator: from the
        ``quat_log`` that gave ``x``), which the implicit step would otherwise recompute."""
        if self.protocol.number == 2:
            omega = self.gain_col * _sums(self.graph, x, True)
            if self.any_implicit:
                v = _sums(self.graph, x, False)
                self._implicit(x, q, q_principal, v, _norm3(v), omega)
            return self._output(omega)
        u = _sums(self.graph, x, False)
        nu = _norm3(u)
        if not self.n_sign:
            omega = self.gain_col * u
        elif self.radial:  # the sign agents' rows may be replaced: select row by row
            unit_scaled = self._radial(x, nu, self._sign_scale(nu)[:, None] * u)
            omega = unit_scaled if self.n_sign == len(u) else np.where(
                self.sign_col, unit_scaled, self.gain_col * u)
        else:
            # a sign agent's row is s_i * u_i, a Lipschitz agent's gain_i * u_i: one product
            # with the per-agent factor chosen (the same products, row by row)
            s = self._sign_scale(nu)
            omega = (s if self.n_sign == len(u) else np.where(self.sign, s, self.gain))[:, None] * u
        if self.saturating:
            omega = self._saturate(omega)
        if self.any_implicit:
            self._implicit(x, q, q_principal, u, nu, omega)
        return self._output(omega)

    def _sign_scale(self, nu: Array) -> Array:
        """``g / |u|`` (0 where ``|u| <= zero_tol`` or ``0``) or, at boundary agents,
        ``g / max(|u|, width)``."""
        gain = self.gain
        s_bl: Array | None = None
        if self.bl_mode != "none":
            s_bl = np.asarray(gain / np.where(nu > self.width, nu, self.width))
            if self.bl_mode == "all":
                return s_bl
        # (nu > zero_tol) & (nu > 0) is nu > zero_tol, as zero_tol >= 0
        live = nu > self.zero_tol
        if _count(live) == len(nu):
            s_plain = gain / nu
        else:  # 0 where not live, g / |u| elsewhere (no 0 / 0 evaluated)
            s_plain = np.divide(gain, nu, out=np.zeros(len(nu)), where=live)
        if s_bl is None:
            return np.asarray(s_plain)
        return np.where(self.boundary, s_bl, s_plain)

    def _radial(self, x: Array, nu: Array, unit_scaled: Array) -> Array:
        """The sliding-consensus selection ``g x / |x|`` where a plain sign agent's sum is zero."""
        at_zero = (nu <= self.zero_tol) & self.at_zero_disc
        nx = np.linalg.norm(x, axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            radial = np.where(nx[:, None] > 0, self.gain_col * x / nx[:, None], 0.0)
        return np.where(at_zero[:, None], radial, unit_scaled)

    def _saturate(self, v: Array) -> Array:
        """``v`` scaled by ``limit / |v|`` on the Lipschitz agents over their limit."""
        nv = _norm3(v)
        big = (nv > self.limit) & self.lin
        if not _count(big):
            return v
        scale = np.divide(self.limit, nv, out=np.ones(len(nv)), where=big)
        return np.where(big[:, None], v * scale[:, None], v)

    def _output(self, omega: Array) -> Array:
        """The actuator stage (non-finite rows to zero, saturation, quantisation)."""
        if _count(np.isfinite(omega)) != omega.size:
            omega = np.where(np.isfinite(omega).all(axis=1, keepdims=True), omega, 0.0)
        return _actuate(self.actuator, omega)

    def _implicit(self, x: Array, q: Array | None, qp: Array | None, v: Array, nv: Array,
                  omega: Array) -> None:
        """Overwrite ``omega`` of the agents of ``which`` that are inside their capture zone
        with the implicit SO(3) step (see :class:`Discretisation`)."""
        zone = self.which & ~(nv > self.capture)
        nz = _count(zone)
        if not nz:
            return
        h = self.h
        if qp is None:  # the firmware renormalises the attitude it receives, and takes w >= 0
            qp = so3.quat_principal(so3.quat_exp(x, libm=True) if q is None else q)
        qq = qp
        every = nz == len(zone)  # the whole fleet: no selection to make
        y = (x if every else x[zone]) + (self.rel_d if every else self.rel_d[zone])[:, None] * (
            v if every else v[zone])
        qy = so3.quat_exp(y, libm=True)
        qrel = so3.quat_mul(so3.quat_conj(qq if every else qq[zone]), qy)
        e = so3.quat_log(qrel, field="implicit step", max_angle=4.0, libm=True)
        ne = _norm3(e)
        sp_ = self.speed if every else self.speed[zone]
        land = ne <= sp_ * h
        # 1/h where the target is within one step, speed / |e| elsewhere (no x / 0 evaluated)
        s = np.divide(sp_, ne, out=np.full(nz, 1.0 / h), where=~land)
        if every:
            omega[...] = s[:, None] * e
        else:
            omega[zone] = s[:, None] * e


def _norm3(v: Array) -> Array:
    """``sqrt(v0*v0 + v1*v1 + v2*v2)`` per row, summed in that order (as the firmware)."""
    sq = v * v
    return np.asarray(np.sqrt(sq[:, 0] + sq[:, 1] + sq[:, 2]))
