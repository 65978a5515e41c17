"""Acquisition: the serial hub (wire protocol, reader, emulator), the simulator and sensor health."""
