"""Portable per-agent controller (pure math; runs under MicroPython)."""
