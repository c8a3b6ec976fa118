"""The rig the SocketCAN suite runs in the emulated VM: shared by the tests and tools/run_socketcan_tests.

The VM runs Python ~18x slower (numpy far slower) and pauses processes for 10-170 ms: a sample can be
100+ ms late. The suite tests frames, filters, counters, watchdogs and restarts, not control
performance, so the rig is made slower to fall: a pendulum of 0.8 m to its centre (a 1.6 m uniform rod)
falls with e-folding 0.33 s instead of 0.19 s, needs more track (soft limit 0.35 m), and the loop runs
at 25 Hz, which leaves the two processes most of the VM's time. The supervision times scale with it:
20 ms of stale data is less than a period at 25 Hz; both timeouts are 0.5 s.

Swing-up (the swing-up scenario; docs/swing-up.md): the 0.8 m pendulum swings with a 2.1 s period, and the
energy a cart pumps per swing is bounded by its travel, so it needs about five swings: 12-15 s in lock-step
(the default limits.swing_time of 15 s would stop it). It gets 40 s, and 0.3 m of its 0.35 m track to swing
in (the default 0.25 m makes it 17-19 s).
"""

RATE_HZ = 25
STALE_TIME_S = 0.5
WATCHDOG_S = 0.5
PEND_M, PEND_L = 0.109, 0.8
PEND_J = PEND_M * (2 * PEND_L) ** 2 / 12  # uniform rod about its centre
SWING_X_MAX_M, SWING_TIME_S = 0.3, 40.0
OVERRIDES = (f"control.rate={RATE_HZ}", f"encoders.rate={RATE_HZ}", f"limits.stale_time={STALE_TIME_S}",
             f"driver.watchdog={WATCHDOG_S}", f"cartpole.l={PEND_L}", f"cartpole.J={PEND_J:.6g}", "limits.x_max=0.35",
             f"limits.swing_x_max={SWING_X_MAX_M}", f"limits.swing_time={SWING_TIME_S}")
