"""I/O shell: MAVLink endpoints and the neighbour mesh (Zenoh, CAN, loopback)."""
