"""Suites of many runs: the fault table (``faults``), the robustness sweep (``robustness``), the
latency/jitter suite (``bench``)."""
