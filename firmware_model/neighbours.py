"""Fixed-capacity neighbour table: latest value wins, each entry stamped with its receive tick.

The graph is known at start-up: :meth:`NeighbourTable.add` registers each neighbour with its
edge weight ``a_ij``. :meth:`NeighbourTable.update` stores a received state if it is finite and
inside the principal ball (``|x| < pi``); anything else is rejected here, counted by kind, and
never reaches the control law. An entry older than the staleness limit is left out of the
neighbour sum (the controller counts it). No allocation after construction.

Portable: imports only ``array`` and ``math``; runs unchanged under MicroPython.
"""

import array
import math

ACCEPTED = 0
REJECT_UNKNOWN = 1  # sender is not a registered neighbour
REJECT_NONFINITE = 2  # NaN or infinite component
REJECT_RANGE = 3  # rotation angle >= pi: no principal axis-angle
REJECT_OLD = 4  # receive tick earlier than the stored one

_PI2 = math.pi * math.pi  # |x| >= pi  <=>  |x|^2 >= pi^2


class NeighbourTable:
    """Neighbour states ``x_j`` (rad, rotation vectors) with weights and receive ticks."""

    def __init__(self, capacity: object) -> None:  # object: validated here (see bridge.accel)
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
            raise ValueError("capacity = " + repr(capacity) + "; allowed: integer >= 1")
        self.capacity = capacity
        self.n = 0
        self.ids = array.array("i", [0] * capacity)
        self.weight = array.array("d", [0.0] * capacity)
        self.x = array.array("d", [0.0] * (3 * capacity))
        self.rx_tick = array.array("d", [-1.0] * capacity)  # -1: nothing received yet
        self.accepted = 0
        self.rejected_unknown = 0
        self.rejected_nonfinite = 0
        self.rejected_range = 0
        self.rejected_old = 0

    def add(self, agent_id: object, weight: object = 1.0) -> int:
        """Register neighbour ``agent_id`` with edge weight ``weight > 0``; return its slot."""
        if isinstance(agent_id, bool) or not isinstance(agent_id, int) or agent_id < 0:
            raise ValueError("neighbour id = " + repr(agent_id) + "; allowed: integer >= 0")
        if not (isinstance(weight, (int, float)) and math.isfinite(weight) and weight > 0):
            raise ValueError("neighbour weight = " + repr(weight) + "; allowed: finite number > 0")
        if self.find(agent_id) >= 0:
            raise ValueError("neighbour id = " + repr(agent_id) + " is already registered")
        if self.n >= self.capacity:
            raise ValueError("neighbour table full: capacity = " + repr(self.capacity))
        k = self.n
        self.ids[k] = agent_id
        self.weight[k] = float(weight)
        self.rx_tick[k] = -1.0
        self.n = k + 1
        return k

    def find(self, agent_id: int) -> int:
        """Slot of ``agent_id`` or ``-1``."""
        ids = self.ids
        for k in range(self.n):
            if ids[k] == agent_id:
                return k
        return -1

    def update(self, agent_id: int, x0: float, x1: float, x2: float, tick: float) -> int:
        """Store neighbour ``agent_id``'s state received at base tick ``tick``; return a status
        code (``ACCEPTED`` or one of the ``REJECT_*`` kinds, each counted)."""
        ids = self.ids
        k = 0
        n = self.n
        while k < n and ids[k] != agent_id:
            k += 1
        if k == n:
            self.rejected_unknown += 1
            return REJECT_UNKNOWN
        s = x0 * x0 + x1 * x1 + x2 * x2
        if s - s != 0.0:  # NaN or inf in any component (inf - inf is NaN), or s overflowed
            if x0 - x0 == 0.0 and x1 - x1 == 0.0 and x2 - x2 == 0.0:  # finite but huge
                self.rejected_range += 1
                return REJECT_RANGE
            self.rejected_nonfinite += 1
            return REJECT_NONFINITE
        if s >= _PI2:
            self.rejected_range += 1
            return REJECT_RANGE
        if tick < self.rx_tick[k]:
            self.rejected_old += 1
            return REJECT_OLD
        xs = self.x
        j = 3 * k
        xs[j] = x0
        xs[j + 1] = x1
        xs[j + 2] = x2
        self.rx_tick[k] = tick
        self.accepted += 1
        return ACCEPTED

    def forget(self, agent_id: int) -> None:
        """Mark a neighbour as never heard (e.g. its liveliness token vanished)."""
        k = self.find(agent_id)
        if k >= 0:
            self.rx_tick[k] = -1.0
