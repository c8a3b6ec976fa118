"""``hil identify``: experiments on the rig over CAN, a grey-box fit of the rig's physics, a parameter file.

record.py (frames -> arrays, traces), experiments.py (the safe experiment programme), session.py (running it
against an in-process lock-step rig or a bus), fit.py (the fit), report.py (TOML, JSON, validation, plot).
"""
