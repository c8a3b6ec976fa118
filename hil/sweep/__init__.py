"""Sweeps: many lock-step runs, described as data, run serially, on a process pool or on Dask.

- :mod:`hil.sweep.spec`: :class:`RunSpec`, :class:`Sweep`, the TOML form, per-run seeds;
- :mod:`hil.sweep.execute`: one run -> one row (run kinds, ``sim`` built in);
- :mod:`hil.sweep.backends`: serial, local pool, Dask distributed;
- :mod:`hil.sweep.store`: the CSV that rows stream to, and resume from;
- :mod:`hil.sweep.engine`: the loop, signals, progress;
- :mod:`hil.sweep.report`: success rates per axis, the plot.
"""
