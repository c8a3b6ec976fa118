"""What a user runs: the simulation (``sim``), the controller on a bus (``run``), the bring-up check
(``check``), how a run ended (``outcome``), plots (``plot``)."""
