"""firmware-sim: the simulated rig (physics, encoder node, motor driver node) on a CAN bus."""
