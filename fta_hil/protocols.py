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
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from .errors import ConfigError
from .graphs import Graph

__all__ = [
    "LAW_KINDS",
    "AgentLaw",
    "Protocol",
    "compute_rates",
    "neighbour_sums",
]

LawKind = Literal["sign", "linear", "saturated"]
LAW_KINDS: tuple[LawKind, ...] = ("sign", "linear", "saturated")
LAW_CODE = {"sign": 0, "linear": 1, "saturated": 2}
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
        return self.kind != "sign"


@dataclass(frozen=True)
class Protocol:
    """A complete control configuration for ``n`` agents.

    ``number`` selects protocol 1 (``laws`` per agent) or protocol 2 (``gains`` per agent, rad/s
    per edge and axis). ``sign_zero`` / ``zero_tol`` choose what a sign agent does when its
    neighbour sum is (numerically) zero: ``"zero"`` (the paper's sign(0) = 0) or ``"radial"``
    (the sliding-consensus selection of Example 1, simulator only).
    """

    number: Literal[1, 2]
    laws: tuple[AgentLaw, ...] = ()
    gains: tuple[float, ...] = ()
    sign_zero: Literal["zero", "radial"] = "zero"
    zero_tol: float = 0.0
    _arrays: dict[str, Array] = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.number not in (1, 2):
            raise ConfigError("protocol", self.number, "1 or 2")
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
        if lipschitz_kind == "sign":
            raise ConfigError("lipschitz_kind", lipschitz_kind, "linear | saturated")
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

    # ---------------------------------------------------------------- properties
    @property
    def n(self) -> int:
        return len(self.laws) if self.number == 1 else len(self.gains)

    @property
    def lipschitz_agents(self) -> tuple[int, ...]:
        """The set ``I_c`` (protocol 1)."""
        return tuple(i for i, law in enumerate(self.laws) if law.lipschitz)

    def arrays(self) -> tuple[NDArray[np.int8], Array, Array]:
        """Per-agent ``(kind_code, gain, limit)`` arrays (sign = 0, linear = 1, saturated = 2)."""
        if not self._arrays:
            if self.number == 1:
                code = np.array([LAW_CODE[law.kind] for law in self.laws], dtype=np.float64)
                gain = np.array([law.gain for law in self.laws])
                lim = np.array([law.limit for law in self.laws])
            else:
                code = np.zeros(self.n)
                gain = np.array(self.gains, dtype=np.float64)
                lim = np.full(self.n, math.inf)
            self._arrays.update(code=code, gain=gain, limit=lim)
        return self._arrays["code"].astype(np.int8), self._arrays["gain"], self._arrays["limit"]

    def rate_bound(self, graph: Graph) -> Array:
        """Largest possible ``|omega_i|`` of the sign-type agents (rad/s), ``0`` for Lipschitz ones.

        Used to size the chattering band ``~ rate * dt`` of a discrete-time run."""
        code, gain, _ = self.arrays()
        if self.number == 2:
            return np.asarray(gain * graph.degree * math.sqrt(3.0))
        return np.where(code == 0, gain, 0.0)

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
    """``u_i = sum_j a_ij (x_j - x_i) = -(L x)_i`` for ``x`` of shape ``(n, 3)``."""
    return np.asarray(-(graph.laplacian @ x))


def _incidence_sparse(graph: Graph) -> sp.csr_matrix:
    key = "_Bsp"
    cache = graph._cache
    if key not in cache:
        cache[key] = sp.csr_matrix(graph.incidence)
    B = cache[key]
    assert isinstance(B, sp.csr_matrix)
    return B


def compute_rates(protocol: Protocol, graph: Graph, x: Array) -> Array:
    """Body-rate commands ``omega`` (rad/s, body frame), shape ``(n, 3)``, for states ``x`` (rad).

    Pure function of the current states: the discrete-time simulator applies it as a
    zero-order hold over each step, as a fixed-rate controller would.
    """
    code, gain, limit = protocol.arrays()
    if protocol.number == 2:
        B = _incidence_sparse(graph)
        # d_k = x_tail - x_head for edge k=(i, j); agent i gets w*sign(x_j - x_i) = -w*sign(d),
        # agent j gets +w*sign(d): omega = -B diag(w) sign(B^T x).
        d = np.asarray(B.T @ x)
        s = np.sign(d) * graph.weights[:, None]
        return np.asarray(-(B @ s)) * gain[:, None]
    u = neighbour_sums(graph, x)
    nu = np.linalg.norm(u, axis=1)
    omega = np.empty_like(u)
    sgn = code == 0
    if np.any(sgn):
        with np.errstate(invalid="ignore", divide="ignore"):
            unit = u / nu[:, None]
        at_zero = nu <= protocol.zero_tol
        if protocol.sign_zero == "radial":
            nx = np.linalg.norm(x, axis=1)
            with np.errstate(invalid="ignore", divide="ignore"):
                radial = np.where(nx[:, None] > 0, x / nx[:, None], 0.0)
            unit = np.where(at_zero[:, None], radial, unit)
        else:
            unit = np.where(at_zero[:, None], 0.0, unit)
        omega[sgn] = gain[sgn, None] * unit[sgn]
    lin = ~sgn
    if np.any(lin):
        v = gain[lin, None] * u[lin]
        nv = np.linalg.norm(v, axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            scale = np.where(nv > limit[lin], limit[lin] / nv, 1.0)
        omega[lin] = v * scale[:, None]
    return omega
