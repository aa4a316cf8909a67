"""The view's channels and messages: one place that turns a fleet's frame into Foxglove messages.

A *frame* is what the view knows of the fleet at one moment: each agent's attitude quaternion,
when it was sampled, and the body-rate command it last reported. :class:`FleetView` logs it on
a :class:`foxglove.Context` (every sink of the context gets it: an MCAP writer, a WebSocket
server) as

* ``/fleet/transforms`` (``foxglove.FrameTransforms``): ``world`` -> ``agent_i`` per agent, the
  translation its place in the layout (:func:`layout`), the rotation its attitude, stamped with
  its sample's time;
* ``/fleet/scene`` (``foxglove.SceneUpdate``): three axes per body (x red, y green, z blue, in
  ``agent_i``) with its number, and the graph's edges between neighbours (in ``world``);
* ``/fleet/metrics`` (JSON): the largest pairwise disagreement with its band, and
  ``V = sqrt(x^T (L kron I3) x)`` with Theorem 1's guaranteed line ``V(0) - rate t``;
* ``/fleet/rates`` (JSON): each agent's body-rate command (rad/s, FRD);
* ``/fleet/theorem`` (JSON): the verdict and the bound, logged at the start.

The scene and the verdict are logged again every :data:`STATIC_PERIOD_S` of simulated time, so
a viewer that seeks in a recording gets them, and with the next frame after a viewer of the
live server subscribes to them. Times are simulated time
since tick 0 (ns from the epoch, as MCAP and Foxglove count them: a run starts at 1970-01-01).

Frames: ``world`` is the inertial frame the plants integrate in (MAVLink reports it as NED,
with FRD bodies); the quaternions are those of the plants (``(w, x, y, z)`` body to world).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from fta_hil.core import so3
from fta_hil.core.graphs import Graph
from fta_hil.core.metrics import lyapunov_v, max_pairwise_disagreement

if TYPE_CHECKING:
    import foxglove

    from fta_hil.core.protocols import Protocol

__all__ = ["JSON_SCHEMAS", "STATIC_PERIOD_S", "STATIC_TOPICS", "TOPICS", "FleetView", "ViewModel", "layout"]

Array = NDArray[np.float64]

#: topic -> schema name (the Foxglove schemas by their names; ours are JSON Schemas)
TOPICS: dict[str, str] = {
    "/fleet/transforms": "foxglove.FrameTransforms",
    "/fleet/scene": "foxglove.SceneUpdate",
    "/fleet/metrics": "fta_hil.Metrics",
    "/fleet/rates": "fta_hil.RateCommands",
    "/fleet/theorem": "fta_hil.Theorem",
}

#: the scene and the verdict are logged again this often (simulated s), and with the next frame
#: after a viewer subscribes to either
STATIC_PERIOD_S = 1.0
STATIC_TOPICS = ("/fleet/scene", "/fleet/theorem")
#: length of each body's axes (m); the layout keeps bodies this far apart at least twice over
AXIS_M = 1.0
_SPACING_M = 3.0 * AXIS_M

_NUM = {"type": "number"}
_NUM_OR_NULL = {"type": ["number", "null"]}

JSON_SCHEMAS: dict[str, dict[str, Any]] = {
    "fta_hil.Metrics": {
        "title": "fta_hil.Metrics",
        "description": "The fleet's disagreement and Lyapunov function at one frame",
        "type": "object",
        "properties": {
            "t": {**_NUM, "description": "simulated time (s)"},
            "disagreement": {**_NUM_OR_NULL, "description": "max_ij |x_i - x_j| (rad); null "
                             "until every agent was heard"},
            "band": {**_NUM_OR_NULL, "description": "the chattering band a fixed-rate sign law "
                     "settles in (rad): the run's convergence tolerance"},
            "V": {**_NUM_OR_NULL, "description": "sqrt(x^T (L kron I3) x) (rad)"},
            "V_guaranteed": {**_NUM_OR_NULL, "description": "Theorem 1's line V(0) - rate t, "
                             "floored at 0 (rad); null without Theorem 1"},
            "agents_heard": {"type": "integer"},
        },
        "required": ["t", "disagreement", "band", "V", "V_guaranteed", "agents_heard"],
    },
    "fta_hil.RateCommands": {
        "title": "fta_hil.RateCommands",
        "description": "Each agent's body-rate command (rad/s, FRD): the rates its plant held "
                       "over the period ending at t_s",
        "type": "object",
        "properties": {
            "t": {**_NUM, "description": "simulated time of the frame (s)"},
            "agents": {"type": "array", "items": {
                "type": "object",
                "properties": {"agent": {"type": "integer"}, "t_s": _NUM,
                               "x": _NUM, "y": _NUM, "z": _NUM},
                "required": ["agent", "t_s", "x", "y", "z"],
            }},
        },
        "required": ["t", "agents"],
    },
    "fta_hil.Theorem": {
        "title": "fta_hil.Theorem",
        "description": "What the paper guarantees for the run (fta_hil.core.theory.assess)",
        "type": "object",
        "properties": {
            "summary": {"type": "string"},
            "theorem1": {"type": ["boolean", "null"]},
            "theorem2": {"type": ["boolean", "null"]},
            "bound_s": {**_NUM_OR_NULL, "description": "Theorem 1's bound on the convergence "
                        "time (s)"},
            "V0": _NUM_OR_NULL,
            "rate": {**_NUM_OR_NULL, "description": "slope of the guaranteed line (rad/s)"},
            "band": _NUM_OR_NULL,
            "agents": {"type": "integer"},
            "dt_s": _NUM,
            "edges": {"type": "array", "items": {"type": "array", "items": {"type": "integer"}}},
        },
        "required": ["summary", "agents", "dt_s"],
    },
}


def layout(n: int) -> Array:
    """Where each of ``n`` bodies sits in ``world`` (m, shape ``(n, 3)``, z = 0): on a circle
    ``_SPACING_M`` apart along it (up to 32 bodies; the graph's edges are chords), else on a
    square grid ``_SPACING_M`` apart. No two are closer than ``_SPACING_M``: three axis lengths."""
    if n <= 32:
        r = max(_SPACING_M, _SPACING_M / (2.0 * math.sin(math.pi / max(n, 2))))
        a = 2.0 * math.pi * np.arange(n) / max(n, 1)
        return np.stack([r * np.cos(a), r * np.sin(a), np.zeros(n)], axis=1)
    cols = math.ceil(math.sqrt(n))
    i = np.arange(n)
    return np.stack([(i % cols) * _SPACING_M, (i // cols) * _SPACING_M, np.zeros(n)],
                    axis=1).astype(np.float64)


@dataclass(frozen=True)
class ViewModel:
    """What the view knows of the fleet besides its frames: its size, control period (s), its
    graph (None: frames only, no edges, disagreement and V only), the verdict and the
    disagreement's band."""

    n: int
    dt: float
    graph: Graph | None = None
    theorem: dict[str, Any] = field(default_factory=dict)
    band: float | None = None

    @classmethod
    def of_fleet(cls, graph: Graph, x0: Array, params: Sequence[dict[str, float]], dt: float,
                 band: float | None) -> ViewModel:
        """The model of a fleet: what :func:`fta_hil.core.theory.assess` says of its firmware's
        protocol from ``x0`` (as the fleet's plots do)."""
        from fta_hil.core.protocols import Protocol

        return cls.of_protocol(graph, Protocol.of_firmware(params), x0, dt, band)

    @classmethod
    def of_protocol(cls, graph: Graph, protocol: Protocol, x0: Array, dt: float,
                    band: float | None) -> ViewModel:
        """The model of a configuration (a simulation's): what
        :func:`fta_hil.core.theory.assess` says of ``protocol`` on ``graph`` from ``x0``."""
        from fta_hil.core.theory import assess

        v = assess(graph, protocol, np.asarray(x0))
        rate = v.guaranteed_rate
        theorem = {"summary": v.summary, "theorem1": v.theorem1, "theorem2": v.theorem2,
                   "bound_s": v.bound, "V0": v.V0, "rate": rate, "band": band,
                   "agents": graph.n, "dt_s": dt,
                   "edges": [[int(a), int(b)] for a, b in graph.edges]}
        return cls(graph.n, dt, graph, theorem, band)

    @classmethod
    def frames_only(cls, n: int, dt: float) -> ViewModel:
        """A fleet known only by its size (``fta-hil view`` without a spec)."""
        return cls(n, dt, None, {"summary": "no spec: frames only (no graph, no verdict)",
                                 "theorem1": None, "theorem2": None, "bound_s": None,
                                 "V0": None, "rate": None, "band": None, "agents": n,
                                 "dt_s": dt, "edges": []})

    def guaranteed_v(self, t: float) -> float | None:
        """Theorem 1's line at ``t`` (s): ``max(0, V(0) - rate t)``; None without Theorem 1."""
        rate, V0 = self.theorem.get("rate"), self.theorem.get("V0")
        if rate is None or V0 is None:
            return None
        return max(0.0, float(V0) - float(rate) * t)


def _ns(t: float) -> int:
    return round(t * 1e9)


class FleetView:
    """The channels of :data:`TOPICS` on ``context`` and what is logged on them.

    :meth:`log_frame` logs one frame (every channel but the scene and the verdict, which
    :meth:`log_frame` logs itself at the first frame and every :data:`STATIC_PERIOD_S` after).
    Counts of what was logged are in :attr:`counts` (topic -> messages)."""

    def __init__(self, model: ViewModel, context: foxglove.Context) -> None:
        import foxglove
        from foxglove.channels import FrameTransformsChannel, SceneUpdateChannel

        self.model = model
        self._tf = FrameTransformsChannel("/fleet/transforms", context=context)
        self._scene = SceneUpdateChannel("/fleet/scene", context=context)
        self._json = {topic: foxglove.Channel(topic, schema=JSON_SCHEMAS[TOPICS[topic]],
                                              message_encoding="json", context=context)
                      for topic in ("/fleet/metrics", "/fleet/rates", "/fleet/theorem")}
        self.counts = dict.fromkeys(TOPICS, 0)
        self._positions = layout(model.n)
        self._next_static: float | None = None
        #: log the scene and the verdict with the next frame (a viewer subscribed to them)
        self.static_due = False

    def restart(self) -> None:
        """A new run begins: the scene and the verdict go out again with its first frame."""
        self._next_static = None

    def _log_json(self, topic: str, msg: dict[str, Any], t: float) -> None:
        self._json[topic].log(json.dumps(msg, allow_nan=False).encode(), log_time=_ns(t))
        self.counts[topic] += 1

    def log_static(self, t: float) -> None:
        """The verdict and the scene (axes per body, the graph's edges), at ``t`` (s)."""
        self._log_json("/fleet/theorem", self.model.theorem, t)
        self._scene.log(self._scene_update(t), log_time=_ns(t))
        self.counts["/fleet/scene"] += 1

    def _scene_update(self, t: float) -> Any:
        from foxglove.messages import (
            ArrowPrimitive,
            Color,
            LinePrimitive,
            LinePrimitiveLineType,
            Point3,
            Pose,
            Quaternion,
            SceneEntity,
            SceneUpdate,
            TextPrimitive,
            Timestamp,
            Vector3,
        )

        stamp = Timestamp(*divmod(_ns(t), 1_000_000_000))
        # an arrow points along its pose's +x: turn it onto each body axis
        s = math.sqrt(0.5)
        axes = ((Quaternion(x=0.0, y=0.0, z=0.0, w=1.0), Color(r=0.9, g=0.1, b=0.1, a=1.0)),
                (Quaternion(x=0.0, y=0.0, z=s, w=s), Color(r=0.1, g=0.8, b=0.1, a=1.0)),
                (Quaternion(x=0.0, y=-s, z=0.0, w=s), Color(r=0.1, g=0.3, b=0.95, a=1.0)))
        origin = Vector3(x=0.0, y=0.0, z=0.0)
        entities = []
        for i in range(self.model.n):
            arrows = [ArrowPrimitive(pose=Pose(position=origin, orientation=q),
                                     shaft_length=0.8 * AXIS_M, shaft_diameter=0.05 * AXIS_M,
                                     head_length=0.2 * AXIS_M, head_diameter=0.12 * AXIS_M,
                                     color=c) for q, c in axes]
            label = TextPrimitive(pose=Pose(position=Vector3(x=0.0, y=0.0, z=-0.4 * AXIS_M),
                                            orientation=axes[0][0]),
                                  billboard=True, font_size=14.0, scale_invariant=True,
                                  color=Color(r=1.0, g=1.0, b=1.0, a=1.0), text=str(i))
            entities.append(SceneEntity(timestamp=stamp, frame_id=f"agent_{i}", id=f"agent_{i}",
                                        frame_locked=True, arrows=arrows, texts=[label]))
        g = self.model.graph
        if g is not None:
            p = self._positions
            pts = [Point3(x=float(p[k, 0]), y=float(p[k, 1]), z=float(p[k, 2]))
                   for a, b in g.edges for k in (int(a), int(b))]
            edges = LinePrimitive(type=LinePrimitiveLineType.LineList, thickness=0.04,
                                  points=pts, color=Color(r=0.7, g=0.7, b=0.7, a=0.8))
            entities.append(SceneEntity(timestamp=stamp, frame_id="world", id="edges",
                                        lines=[edges]))
        return SceneUpdate(entities=entities)

    def log_frame(self, t: float, q: Array, stamps: Array, omega: Array,
                  omega_stamps: Array) -> None:
        """One frame at ``t`` (s): the agents' quaternions ``q`` (``(n, 4)``, ``(w, x, y, z)``;
        a row of NaN: not heard yet), each sampled at ``stamps`` (s), and their rate commands
        ``omega`` (``(n, 3)``, rad/s) reported at ``omega_stamps`` (s; NaN: none yet)."""
        from foxglove.messages import FrameTransform, FrameTransforms, Quaternion, Timestamp, Vector3

        if self._next_static is None or t >= self._next_static or self.static_due:
            self.static_due = False
            self.log_static(t)
            self._next_static = (math.floor(t / STATIC_PERIOD_S) + 1) * STATIC_PERIOD_S
        heard = ~np.isnan(q[:, 0])
        p = self._positions
        tfs = []
        for i in np.flatnonzero(heard):
            qw, qx, qy, qz = (float(v) for v in q[i])
            ts = Timestamp(*divmod(_ns(float(stamps[i])), 1_000_000_000))
            tfs.append(FrameTransform(
                timestamp=ts, parent_frame_id="world", child_frame_id=f"agent_{i}",
                translation=Vector3(x=float(p[i, 0]), y=float(p[i, 1]), z=float(p[i, 2])),
                rotation=Quaternion(x=qx, y=qy, z=qz, w=qw)))
        self._tf.log(FrameTransforms(transforms=tfs), log_time=_ns(t))
        self.counts["/fleet/transforms"] += 1
        n_heard = int(np.count_nonzero(heard))
        dis = V = None
        if n_heard == self.model.n:
            try:
                x = so3.quat_log(q, libm=True)
            except ValueError:  # an attitude at pi (no unique log): no metrics this frame
                pass
            else:
                dis = max_pairwise_disagreement(x)
                if self.model.graph is not None:
                    V = lyapunov_v(self.model.graph, x)
        self._log_json("/fleet/metrics", {
            "t": t, "disagreement": dis, "band": self.model.band, "V": V,
            "V_guaranteed": self.model.guaranteed_v(t), "agents_heard": n_heard}, t)
        have = ~np.isnan(omega_stamps)
        self._log_json("/fleet/rates", {"t": t, "agents": [
            {"agent": int(i), "t_s": float(omega_stamps[i]), "x": float(omega[i, 0]),
             "y": float(omega[i, 1]), "z": float(omega[i, 2])} for i in np.flatnonzero(have)]}, t)
