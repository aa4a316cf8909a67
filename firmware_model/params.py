"""The controller's parameter table: one declarative source for validation, MAVLink PARAM_*,
the CLI and the docs.

Each row is ``(name, type, default, min, max, unit, description)``: ``type`` is ``"i"`` (integer)
or ``"f"`` (float); names are at most 16 characters (MAVLink ``param_id``). :class:`ParamStore`
holds one agent's values in a fixed array and refuses unknown names, wrong types and values
outside ``[min, max]`` with a message naming the parameter, the value and the range.

Portable: imports only ``array``, ``math`` and the law tables (``laws``); runs unchanged under
MicroPython.
"""

import array
import math

# The codes of FTA_PROTOCOL, FTA_LAW, FTA_DISC and FTA_QUANT are those of the law tables
# (``laws``), re-exported here for the parameter table's users.
from .laws import (
    CODE,
    DISCS,
    LAWS,
    PROTOCOLS,
    QUANTS,
)
from .laws import DISC_BOUNDARY as DISC_BOUNDARY
from .laws import DISC_IMPLICIT as DISC_IMPLICIT
from .laws import DISC_PLAIN as DISC_PLAIN
from .laws import LAW_LINEAR as LAW_LINEAR
from .laws import LAW_SATURATED as LAW_SATURATED
from .laws import LAW_SIGN as LAW_SIGN
from .laws import PROTO_COMPONENT as PROTO_COMPONENT
from .laws import PROTO_DIRECTION as PROTO_DIRECTION
from .laws import QUANT_FLOAT32 as QUANT_FLOAT32
from .laws import QUANT_INT16 as QUANT_INT16
from .laws import QUANT_LEVELS as QUANT_LEVELS
from .laws import QUANT_NONE as QUANT_NONE

# name, type, default, min, max, unit, description. Typed as a tuple of rows of one shape so
# that the compiler indexes it as one (inferred, it is 17 distinct row types, and every
# PARAMS[k] becomes a switch over them all: most of the compile time of the hot path).
# MicroPython parses the annotation and ignores it.
PARAMS: tuple[tuple[str, str, int | float, int | float, int | float, str, str], ...] = (
    ("FTA_PROTOCOL", "i", 1, int(PROTOCOLS[0][CODE]), int(PROTOCOLS[-1][CODE]), "",
     "Protocol: 1 direction-preserving f_i of the neighbour sum, 2 component-wise sign per edge"),
    ("FTA_LAW", "i", 0, int(LAWS[0][CODE]), int(LAWS[-1][CODE]), "",
     "Protocol 1 map f_i: 0 sign (agent not in I_c), 1 linear, 2 saturated linear (in I_c)"),
    ("FTA_GAIN", "f", 1.0, 1e-6, 100.0, "rad/s",
     "Sign gain g: rate of a sign agent (protocol 1) or per edge and axis (protocol 2)"),
    ("FTA_LIN_GAIN", "f", 1.0, 1e-6, 1000.0, "1/s", "Slope k of the linear and saturated maps"),
    ("FTA_LIN_LIMIT", "f", 10.0, 1e-6, 100.0, "rad/s", "Rate limit of the saturated map"),
    ("FTA_DISC", "i", 0, int(DISCS[0][CODE]), int(DISCS[-1][CODE]), "",
     "Discretisation of the sign: 0 plain (chatters ~g*h), 1 boundary layer, 2 implicit SO(3) step"),
    ("FTA_BL_WIDTH", "f", 0.01, 1e-9, 10.0, "rad",
     "Boundary-layer width: g*u/max(|u|, width) (asymptotic inside the layer)"),
    ("FTA_CAPTURE_K", "f", 20.0, 0.0, 1000.0, "",
     "Implicit step: capture zone |u|/d <= K*g*h, where the agent heads along the geodesic"),
    ("FTA_RELAX", "f", 1.0, 0.01, 1.0, "",
     "Implicit step: fraction of the way to the neighbour average targeted in one period "
     "(1 with a Lipschitz agent in the graph; 0.5 when every agent is on sign)"),
    ("FTA_ZERO_TOL", "f", 0.0, 0.0, 1.0, "rad", "Plain sign: sign(u) = 0 for |u| <= this"),
    ("FTA_RATE_MAX", "f", 8.0, 1e-3, 100.0, "rad/s",
     "Actuator full scale: commands are saturated (direction preserved) to this norm per axis"),
    ("FTA_QUANT", "i", 0, int(QUANTS[0][CODE]), int(QUANTS[-1][CODE]), "",
     "Command quantiser: 0 none, 1 int16 counts of RATE_MAX, 2 QUANT_LVL levels, 3 float32"),
    ("FTA_QUANT_LVL", "i", 7, 3, 65535, "", "Levels per axis for FTA_QUANT = 2 (odd: includes 0)"),
    ("FTA_RATE_DIV", "i", 1, 1, 10000, "ticks", "Control period in base ticks (runs when tick % DIV == 0)"),
    ("FTA_BASE_HZ", "f", 1000.0, 1.0, 1e6, "Hz", "Base tick rate; control period h = RATE_DIV / BASE_HZ"),
    ("FTA_STALE_TCK", "i", 50, 1, 1000000, "ticks",
     "A neighbour state older than this many base ticks is left out of the sum (and counted)"),
)

NAME, TYPE, DEFAULT, MIN, MAX, UNIT, DESCRIPTION = 0, 1, 2, 3, 4, 5, 6


def param_index(name: str, rows: "tuple[tuple[str, str, int | float, int | float, int | float, str, str], ...]" = PARAMS) -> int:  # noqa: E501
    """Row of ``name`` in :data:`PARAMS` (or another table of its shape, ``rows``: the
    vehicle's own, :mod:`bridge.mavlink.px4_params`); ``-1`` when unknown."""
    for k in range(len(rows)):
        if rows[k][NAME] == name:
            return k
    return -1


def check_value(name: str, value: object, rows: "tuple[tuple[str, str, int | float, int | float, int | float, str, str], ...]" = PARAMS) -> float:  # noqa: E501
    """Validate ``value`` for parameter ``name`` (of ``rows``, default :data:`PARAMS`); return it
    as a float (integers exactly).

    Raises ``KeyError`` for an unknown name and ``ValueError`` naming value and range."""
    k = param_index(name, rows)
    if k < 0:
        raise KeyError("unknown parameter " + repr(name) + "; known: " + ", ".join(p[0] for p in rows))
    row = rows[k]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(name + " = " + repr(value) + " is not a number; allowed: " + _range_text(row))
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(name + " = " + repr(value) + " is not finite; allowed: "
                         + _range_text(row))
    if row[TYPE] == "i" and v != math.floor(v):
        raise ValueError(name + " = " + repr(value) + " is not an integer; allowed: "
                         + _range_text(row))
    if v < float(row[MIN]) or v > float(row[MAX]):
        raise ValueError(name + " = " + repr(value) + " is out of range; allowed: " + _range_text(row))
    return v


def _range_text(row: "tuple[object, ...]") -> str:
    kind = "integer" if row[TYPE] == "i" else "number"
    unit = (" " + str(row[UNIT])) if row[UNIT] else ""
    return kind + " in [" + repr(row[MIN]) + ", " + repr(row[MAX]) + "]" + unit


class ParamStore:
    """One agent's parameter values, indexed like :data:`PARAMS` (a fixed ``array('d')``).

    ``version`` increments on every accepted change so a controller can re-derive constants.
    """

    def __init__(self, overrides: "dict[str, float] | None" = None) -> None:
        self.values = array.array("d", [float(p[DEFAULT]) for p in PARAMS])
        self.version = 0
        if overrides:
            for name in overrides:
                self.set(name, overrides[name])

    def set(self, name: str, value: object) -> float:
        """Validate and store; return the stored value. On error nothing changes."""
        v = check_value(name, value)
        self.values[param_index(name)] = v
        self.version += 1
        return v

    def get(self, name: str) -> float:
        k = param_index(name)
        if k < 0:
            raise KeyError("unknown parameter " + repr(name))
        return self.values[k]
