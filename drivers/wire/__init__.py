"""Packets as bytes: framing, parsing and status decoding of every protocol family. Pure: no I/O."""
