"""Fuzzers: malformed MAVLink, CAN and Zenoh input against the vehicles, links, buses and a
whole fleet (`fta-hil fuzz`)."""
