"""The control laws, defined once: every protocol, every protocol-1 map ``f_i``, every
discretisation of the sign and every actuator quantiser, each with its code (the value of its
firmware parameter), its name (what the numpy side, the CLI and fleet specs call it) and what the
rest of the project needs to know about it.

Read by the parameter table (``params``: the ranges of ``FTA_PROTOCOL``, ``FTA_LAW``,
``FTA_DISC`` and ``FTA_QUANT``), the controller (``controller``: one branch per code), the numpy
side's configuration types (``fta_hil.core.protocols``), the reference fleet's mapping to
firmware parameters (``fta_hil.fleet.reference``) and the conformance test (``tests/test_laws.py``),
which runs every combination through every implementation. A row here that an implementation
does not handle makes that test fail.

Each table is a tuple of rows, read with the column indices below (plain tuples: MicroPython has
no dataclasses). Every row starts ``(code, name, doc)``; ``doc`` is the row's words in the
description of its parameter. Codes are contiguous and increasing within a table (a test checks
it), so the first and last rows give the parameter's range.

Portable: imports nothing; runs unchanged under MicroPython.
"""

# ---------------------------------------------------------------- codes (parameter values)
PROTO_DIRECTION = 1  # FTA_PROTOCOL: protocol 1, f_i(sum_j a_ij (x_j - x_i))
PROTO_COMPONENT = 2  # FTA_PROTOCOL: protocol 2, sum_j a_ij sign_c(x_j - x_i)
LAW_SIGN = 0  # FTA_LAW: g u/|u| (0 at u = 0)
LAW_LINEAR = 1  # FTA_LAW: k u
LAW_SATURATED = 2  # FTA_LAW: k u, scaled down to the rate limit
DISC_PLAIN = 0  # FTA_DISC: the paper's sign held over one period
DISC_BOUNDARY = 1  # FTA_DISC: boundary layer, g u / max(|u|, width)
DISC_IMPLICIT = 2  # FTA_DISC: implicit step on SO(3) with a capture zone
QUANT_NONE = 0  # FTA_QUANT: float64 commands
QUANT_INT16 = 1  # FTA_QUANT: int16 counts of FTA_RATE_MAX per axis
QUANT_LEVELS = 2  # FTA_QUANT: FTA_QUANT_LVL levels per axis between -FTA_RATE_MAX and +FTA_RATE_MAX
QUANT_FLOAT32 = 3  # FTA_QUANT: IEEE float32 (what MAVLink SET_ATTITUDE_TARGET carries)

# ---------------------------------------------------------------- columns
CODE, NAME, DOC = 0, 1, 2  # every table
LIPSCHITZ, GAIN_PARAM, LIMIT_PARAM = 3, 4, 5  # LAWS
FULL_SCALE = 3  # QUANTS

#: code, name, doc. Protocol 1 gives each agent a map of :data:`LAWS`; protocol 2 has none.
PROTOCOLS = (
    (PROTO_DIRECTION, "direction", "direction-preserving f_i of the neighbour sum"),
    (PROTO_COMPONENT, "component", "component-wise sign per edge"),
)

#: code, name, doc, Lipschitz (the agent is in I_c), the parameter holding its gain, the one
#: holding its rate limit ("" when it has none).
LAWS = (
    (LAW_SIGN, "sign", "sign (agent not in I_c)", False, "FTA_GAIN", ""),
    (LAW_LINEAR, "linear", "linear", True, "FTA_LIN_GAIN", ""),
    (LAW_SATURATED, "saturated", "saturated linear (in I_c)", True, "FTA_LIN_GAIN", "FTA_LIN_LIMIT"),
)

#: code, name, doc. How a sign-type agent's law runs at a fixed period (Lipschitz agents ignore it).
DISCS = (
    (DISC_PLAIN, "plain", "plain (chatters ~g*h)"),
    (DISC_BOUNDARY, "boundary", "boundary layer"),
    (DISC_IMPLICIT, "implicit", "implicit SO(3) step"),
)

#: code, name, doc, full scale (it quantises fractions of FTA_RATE_MAX, which must be finite).
QUANTS = (
    (QUANT_NONE, "none", "none", False),
    (QUANT_INT16, "int16", "int16 counts of RATE_MAX", True),
    (QUANT_LEVELS, "levels", "QUANT_LVL levels", True),
    (QUANT_FLOAT32, "float32", "float32", False),
)


# ---------------------------------------------------------------- reading a table
def names(table: "tuple[tuple[object, ...], ...]") -> "tuple[str, ...]":
    """The names of a table's rows, in code order."""
    return tuple(str(row[NAME]) for row in table)


def codes(table: "tuple[tuple[object, ...], ...]") -> "tuple[int, ...]":
    """The codes of a table's rows, in order."""
    return tuple(_int(row[CODE]) for row in table)


def row_of(table: "tuple[tuple[object, ...], ...]", name: str) -> "tuple[object, ...]":
    """The row called ``name``; ``KeyError`` naming the known ones when there is none."""
    for row in table:
        if row[NAME] == name:
            return row
    raise KeyError(repr(name) + " is not one of " + ", ".join(names(table)))


def code(table: "tuple[tuple[object, ...], ...]", name: str) -> int:
    """The code of the row called ``name`` (``KeyError`` when unknown)."""
    return _int(row_of(table, name)[CODE])


def name_of(table: "tuple[tuple[object, ...], ...]", value: int) -> str:
    """The name of the row whose code is ``value`` (``KeyError`` when none is)."""
    for row in table:
        if row[CODE] == value:
            return str(row[NAME])
    raise KeyError("code " + repr(value) + " is not one of " + ", ".join(str(c) for c in codes(table)))


def flag(table: "tuple[tuple[object, ...], ...]", name: str, column: int) -> bool:
    """A yes/no column (``LIPSCHITZ``, ``FULL_SCALE``) of the row called ``name``."""
    return row_of(table, name)[column] is True


def text(table: "tuple[tuple[object, ...], ...]", name: str, column: int) -> str:
    """A text column (``DOC``, ``GAIN_PARAM``, ``LIMIT_PARAM``) of the row called ``name``."""
    return str(row_of(table, name)[column])


def describe(table: "tuple[tuple[object, ...], ...]") -> str:
    """``"<code> <doc>, <code> <doc>, ..."``: how the table reads in its parameter's description."""
    return ", ".join(str(row[CODE]) + " " + str(row[DOC]) for row in table)


def _int(v: object) -> int:
    if isinstance(v, int):
        return v
    raise TypeError("a code must be an integer, not " + repr(v))
