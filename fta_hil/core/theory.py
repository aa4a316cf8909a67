"""The paper's results as checks on a configuration: which apply, and the finite-time bound.

Results (paper section 4):

* **Lemma 1** (invariance of the ball ``max_i |x_i| <= C < pi``): needs ``n = 2, |I_c| = 0`` or
  ``n >= 2, |I_c| >= 1``. **Lemma 2**: then every solution converges to a static consensus.
* **Theorem 1** (finite time, protocol 1): ``n > 2`` and ``|I_c| = 1``, or ``n = 2`` and
  ``|I_c| <= 1``; graph connected; every ``|x_i(0)| < pi``.
* **Theorem 2** (finite time, protocol 2, local): connected graph and
  ``sum_i |x_i(0)|^2 < pi^2``. The paper states no time bound for it.

Finite-time bound (Theorem 1), with gains. Let ``V(x) = sqrt(x^T (L kron I3) x)``,
``theta_max = max_i |x_i(0)|`` and ``c1 = (theta_max/2) cot(theta_max/2)``: by Lemma 1 the states
stay in the ball of radius ``theta_max``, where the symmetric part of every ``L_{x_i}`` is
``>= c1 I``. A sign agent with gain ``g_i`` contributes ``-g_i (L_i x)^T L_{x_i} (L_i x)/|L_i x| / V
<= -g_i c1 |L_i x| / V`` to ``dV/dt``; a Lipschitz agent contributes ``<= 0``. With
``g = min`` over the sign agents,

    dV/dt <= -g c1 (sum over sign agents of |L_i x|) / V.

If one agent is Lipschitz, the sign agents' sum is ``>= half`` the sum over all agents (because
``sum_i L_i x = 0``); with none, it is the whole sum. And
``(sum_i |L_i x|)^2 >= sum_i |L_i x|^2 = x^T L^2 x >= lambda_2 V^2``. Hence
``dV/dt <= -kappa g c1 sqrt(lambda_2)`` with ``kappa = 1/2`` (``|I_c| = 1``) or ``1``
(``n = 2, I_c`` empty), and

    T <= V(0) / (kappa g c1 sqrt(lambda_2)),   i.e.  T <= 2 V(0) / (g c1 sqrt(lambda_2))  for |I_c| = 1.

The Lipschitz agents' gains do not enter the bound (their term is only dropped).
Weights ``a_ij`` enter through ``L`` (in ``V`` and ``lambda_2``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fta_hil.core import so3
from fta_hil.core.graphs import Graph
from fta_hil.core.protocols import Protocol
from fta_hil.errors import ConfigError

__all__ = ["Verdict", "assess", "finite_time_bound"]


@dataclass(frozen=True)
class Verdict:
    """What the paper guarantees for one configuration and initial condition."""

    protocol: int
    n: int
    n_lipschitz: int
    connected: bool
    theta_max: float
    lambda2: float
    V0: float
    lemma1: bool
    lemma1_reason: str
    theorem1: bool
    theorem1_reason: str
    theorem2: bool
    theorem2_reason: str
    finite_time: bool
    asymptotic: bool
    c1: float | None
    kappa: float | None
    gain: float | None
    bound: float | None

    @property
    def summary(self) -> str:
        """One line: which result applies."""
        if self.protocol == 2:
            return "Theorem 2: finite time (local)" if self.theorem2 else "no guarantee (Theorem 2 fails)"
        if self.theorem1:
            return f"Theorem 1 ({'i' if self.n > 2 else 'ii'}): finite time, T <= {self.bound:.4g} s"
        if self.lemma1:
            return "Lemma 1/2 only: asymptotic consensus, finite time not guaranteed"
        return "no guarantee: sliding consensus may leave the pi-ball (Example 1)"

    @property
    def guaranteed_rate(self) -> float | None:
        """Slope (rad/s) of the line ``V(0) - rate t`` that Theorem 1 keeps ``V`` under
        (``kappa g c1 sqrt(lambda_2)``, its bound ``V(0) / rate``); None without Theorem 1."""
        if self.bound is None or not self.c1 or not self.kappa or not self.gain:
            return None
        return self.kappa * self.gain * self.c1 * math.sqrt(self.lambda2)

    def as_dict(self) -> dict[str, object]:
        d = asdict(self)
        d["summary"] = self.summary
        return d


def _states(graph: Graph, x0: ArrayLike) -> NDArray[np.float64]:
    """``x0`` validated as rotation vectors of shape ``(n, 3)`` for this graph."""
    x = so3.validate_rotvecs(x0, field="x0")
    if x.shape != (graph.n, 3):
        raise ConfigError("x0", f"array of shape {x.shape}", f"shape ({graph.n}, 3)")
    return x


def finite_time_bound(
    graph: Graph, x0: ArrayLike, *, gain: float, n_lipschitz: int
) -> tuple[float, float, float]:
    """``(bound, c1, kappa)`` of Theorem 1 for sign gain ``gain`` (rad/s); see module docstring."""
    x = _states(graph, x0)
    if isinstance(gain, bool) or not isinstance(gain, (int, float)) or not 0 < gain < math.inf:
        raise ConfigError("gain", gain, "a finite number of rad/s > 0")
    if not (n_lipschitz == 1 or (n_lipschitz == 0 and graph.n == 2)):
        raise ConfigError("n_lipschitz", n_lipschitz, "1, or 0 when n = 2 (Theorem 1)")
    theta = float(np.max(np.linalg.norm(x, axis=1)))
    c1 = float(so3.c1_coefficient(theta))
    kappa = 0.5 if n_lipschitz == 1 else 1.0
    d = x[graph.edges[:, 0]] - x[graph.edges[:, 1]]
    V0 = math.sqrt(float(np.dot(graph.weights, np.einsum("ij,ij->i", d, d))))
    return V0 / (kappa * gain * c1 * math.sqrt(graph.lambda2)), c1, kappa


def assess(graph: Graph, protocol: Protocol, x0: ArrayLike) -> Verdict:
    """Check Lemma 1, Theorem 1 and Theorem 2 for this graph, protocol and initial condition."""
    protocol.validate_for(graph)
    x = _states(graph, x0)
    n = graph.n
    norms = np.linalg.norm(x, axis=1)
    theta = float(np.max(norms))
    d = x[graph.edges[:, 0]] - x[graph.edges[:, 1]]
    V0 = math.sqrt(float(np.dot(graph.weights, np.einsum("ij,ij->i", d, d))))
    lam2 = graph.lambda2
    in_ball = theta < math.pi  # always true after validate_rotvecs; kept explicit
    no = "n/a (protocol 2)"
    if protocol.number == 2:
        s2 = float(np.sum(norms**2))
        ok2 = s2 < math.pi**2
        why2 = (
            f"connected graph and sum |x_i(0)|^2 = {s2:.4g} < pi^2 = {math.pi**2:.4g}"
            if ok2
            else f"sum |x_i(0)|^2 = {s2:.4g} >= pi^2 = {math.pi**2:.4g}: outside the local region"
        )
        return Verdict(2, n, 0, True, theta, lam2, V0, False, no, False, no, ok2, why2,
                       ok2, ok2, None, None, None, None)

    nc = len(protocol.lipschitz_agents)
    if n == 2 and nc == 0:
        l1, r1 = True, "n = 2 and I_c is empty (Lemma 1 (i))"
    elif nc >= 1:
        l1, r1 = True, f"|I_c| = {nc} >= 1 (Lemma 1 (ii))"
    else:
        l1, r1 = False, f"n = {n} > 2 with every agent on sign: sliding consensus can leave the ball"
    if n > 2 and nc == 1:
        t1, rt = True, f"n = {n} > 2 and |I_c| = 1 (Theorem 1 (i))"
    elif n == 2 and nc <= 1:
        t1, rt = True, f"n = 2 and |I_c| = {nc} <= 1 (Theorem 1 (ii))"
    elif n > 2 and nc == 0:
        t1, rt = False, "|I_c| = 0 with n > 2: Lemma 1 fails (Example 1)"
    elif n == 2:
        t1, rt = False, "n = 2 with both agents Lipschitz: the closed loop is Lipschitz, only asymptotic"
    elif nc == n:
        t1, rt = False, f"all {n} agents Lipschitz: the closed loop is Lipschitz, only asymptotic"
    else:
        t1, rt = False, f"|I_c| = {nc} > 1: only asymptotic is proven (Remark 2 conjectures no finite time)"
    t1 = t1 and in_ball
    bound = c1 = kappa = g = None
    if t1:
        sign_gains = [law.gain for law in protocol.laws if not law.lipschitz]
        g = float(min(sign_gains))
        bound, c1, kappa = finite_time_bound(graph, x, gain=g, n_lipschitz=nc)
    return Verdict(1, n, nc, True, theta, lam2, V0, l1, r1, t1, rt, False, no,
                   t1, l1, c1, kappa, g, bound)
