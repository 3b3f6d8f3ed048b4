"""Servos without hardware: the in-process mock bus, the byte-level emulator and their shared motion model."""
