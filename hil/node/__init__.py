"""The controller process's node: the hardware interface (frames <-> Reading and Command), the
read -> update -> write cycle on it, and its telemetry."""
