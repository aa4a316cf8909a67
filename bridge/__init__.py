"""I/O shell: MAVLink endpoints and the neighbour mesh (Zenoh, CAN, loopback)."""

from bridge import accel as _accel  # first: picks the compiled hot path or pure Python (see accel)

del _accel
