# cython: language_level=3, boundscheck=False, wraparound=False
"""Compiled twins of the lock-step loop's arithmetic kernels (built at install when a C compiler is there).

- :class:`FreeRun`: the plant's frictionless advance, the generated ``run`` of
  :func:`firmware_sim.plant.free_step_source` for any constants (they are fields here, not literals).
- :class:`Step`: the plant's step in fixed stick/slip modes (``Plant._step_py``), what a rig with dry friction
  takes a substep at a time and again for each event it locates.
- :func:`data_frame_bits`: :func:`firmware_sim.bus_timing.frame_bits` of an 11-bit data frame.

Each does the same IEEE double / integer operations in the same order as its Python original (compiled
with ``-ffp-contract=off``: no fused multiply-adds), so a run gives the same numbers to the last bit with
or without this module; the tests hold them equal. ``HIL_ACCEL=0`` in the environment leaves it unused.
"""

cimport cython
from libc.math cimport ceil, cos, exp, expm1, fabs, sin


cdef class _Drive:
    """What both plant kernels share: the constants of the equations and the drive, the current's clamp, the
    electrical factors of a step (the plant's own cache first) and the ETDRK4 step itself.

    The coefficients (a11 [kg], ml [kg m], jp [kg m^2], mgl [N m], b [N s/m]), pivot damping [N m s/rad],
    force per ampere kf [N/A], back-EMF per speed ke [V s/m], R [ohm], L [H] (0: quasi-static current), the
    current limit [A] (not > 0: none), the cart's coulomb force [N] and the pivot's coulomb torque [N m].
    ``cache`` is the plant's dict of electrical factors by h (``Plant._phi_cache``): looked up first, and what
    is computed here goes into it.
    """

    cdef double a11, ml, jp, mgl, b, pd, kf, ke, R, L, lim, coulomb, pc
    cdef bint inductive, limited
    cdef dict cache

    def __init__(self, double a11, double ml, double jp, double mgl, double b, double pd, double kf, double ke,
                 double R, double L, double lim, double coulomb, double pc, dict cache):
        self.a11, self.ml, self.jp, self.mgl, self.b, self.pd = a11, ml, jp, mgl, b, pd
        self.kf, self.ke, self.R, self.L, self.lim = kf, ke, R, L, lim
        self.coulomb, self.pc = coulomb, pc
        self.inductive, self.limited = L > 0, lim > 0  # L >= 0 (params.validate): not inductive is L == 0
        self.cache = cache

    cdef int _factors(self, double h, double* f) except -1:
        """``Plant._phis(h)`` into f[0:6]: the cached factors, or computed (and cached) here."""
        got = self.cache.get(h)
        if got is None:
            got = self._phis(h)
        f[0], f[1], f[2], f[3], f[4], f[5] = got
        return 0

    cdef tuple _phis(self, double h):
        """:meth:`firmware_sim.plant.Plant._phis` for an h not in the cache: computed and cached the same way."""
        cdef double z = -h * self.R / self.L
        cdef double hz = 0.5 * z
        cdef double p1, p2, p3, q1, e2
        if fabs(hz) >= 0.5:
            p1 = expm1(z) / z
            p2 = (p1 - 1.0) / z
            p3 = (p2 - 0.5) / z
            q1 = expm1(hz) / hz
        else:
            p1, p2, p3 = _phi(z, 1)
            q1 = _phi(hz, 0)[0]
        e2 = exp(hz)
        got = (e2, q1, e2 * e2, p1 - 3.0 * p2 + 4.0 * p3, 2.0 * p2 - 4.0 * p3, 4.0 * p3 - p2)
        if len(self.cache) > 64:
            self.cache.clear()
        self.cache[h] = got
        return got

    cdef inline double _clamp(self, double value) noexcept:
        if not self.limited:
            return value
        if not value <= self.lim:
            return self.lim
        if value < -self.lim:
            return -self.lim
        return value

    @cython.cdivision(True)  # det > 0 (M > 0 and J > 0: (M + m)(J + m l^2) > (m l)^2); a11, jp > 0
    cdef inline void _accel(self, double th, double w, double v, double i, double disturbance, int cart, int pivot,
                            bint dry, double* a, double* b) noexcept:
        """(theta_dd, x_dd) at one stage: ``compile_accelerations``' accel in the modes (cart, pivot) when ``dry``,
        else the frictionless stage of ``free_step_source`` (both sliding, no friction terms at all)."""
        cdef double sn = sin(th)
        cdef double r1 = self.kf * i + disturbance - self.b * v + self.ml * w * w * sn
        cdef double r2 = self.mgl * sn - self.pd * w
        cdef double a12 = self.ml * cos(th)
        cdef double det
        if dry:
            r1 -= self.coulomb * cart
            r2 -= self.pc * pivot
        if cart and pivot:
            det = self.a11 * self.jp - a12 * a12
            a[0], b[0] = (self.a11 * r2 - a12 * r1) / det, (self.jp * r1 - a12 * r2) / det
        elif cart:
            a[0], b[0] = 0.0, r1 / self.a11
        elif pivot:
            a[0], b[0] = r2 / self.jp, 0.0
        else:
            a[0], b[0] = 0.0, 0.0

    @cython.cdivision(True)  # L > 0 where divided by, R > 0, h / 6
    cdef void _rk4(self, double* y, double h, const double* f, double voltage, double disturbance, int cart,
                   int pivot, bint dry) noexcept:
        """One ETDRK4 step of h [s] of y = (theta, theta_dot, x, x_dot, i), in place; f: the factors of h.

        The stages in the order of ``Plant._step_py``: stage k starts from y plus its fraction of h (0, h/2,
        h/2, h) times the slopes of stage k - 1; its current is the exponential step from the stage before's
        back-EMF (inductive) or the quasi-static current of its speed (L = 0, as ``accel`` computes it).
        """
        cdef double th = y[0], w = y[1], x = y[2], v = y[3], i = y[4]
        cdef double W[4]
        cdef double A[4]
        cdef double B[4]
        cdef double V[4]
        cdef double I[4]
        cdef double N[4]
        cdef double hh2 = 0.5 * h, hh = 0.0, frac, cur, k
        cdef int j
        if self.inductive:
            hh = hh2 * f[1]
        for j in range(4):
            if j == 0:
                W[0], V[0], cur = w, v, i
                if not self.inductive:
                    cur = self._clamp((voltage - self.ke * v) / self.R)
                self._accel(th, w, v, cur, disturbance, cart, pivot, dry, &A[0], &B[0])
            else:
                frac = h if j == 3 else hh2
                W[j], V[j] = w + frac * A[j - 1], v + frac * B[j - 1]
                if self.inductive:
                    N[j - 1] = (voltage - self.ke * V[j - 1]) / self.L
                    cur = f[0] * (I[1] if j == 3 else i) + hh * (2.0 * N[2] - N[0] if j == 3 else N[j - 1])
                    cur = self._clamp(cur)
                else:
                    cur = self._clamp((voltage - self.ke * V[j]) / self.R)
                self._accel(th + frac * W[j - 1], W[j], V[j], cur, disturbance, cart, pivot, dry, &A[j], &B[j])
            I[j] = cur
        k = h / 6.0
        y[3] = v + k * (B[0] + 2.0 * B[1] + 2.0 * B[2] + B[3])
        if self.inductive:
            N[3] = (voltage - self.ke * V[3]) / self.L
            y[4] = self._clamp(f[2] * i + h * (f[3] * N[0] + f[4] * (N[1] + N[2]) + f[5] * N[3]))
        else:
            y[4] = self._clamp((voltage - self.ke * y[3]) / self.R)
        y[0] = th + k * (W[0] + 2.0 * W[1] + 2.0 * W[2] + W[3])
        y[1] = w + k * (A[0] + 2.0 * A[1] + 2.0 * A[2] + A[3])
        y[2] = x + k * (V[0] + 2.0 * V[1] + 2.0 * V[2] + V[3])


cdef class FreeRun(_Drive):
    """``run(s, dt, voltage, disturbance) -> substeps left`` on a :class:`~firmware_sim.plant.PlantState`: the
    generated ``run`` of :func:`~firmware_sim.plant.free_step_source` (its substeps, the same operations). The
    constants as :class:`_Drive` (no dry friction), then the half travel x_stop [m] and the substep bound
    max_step [s]."""

    cdef double x_stop, max_step

    def __init__(self, double a11, double ml, double jp, double mgl, double b, double pd, double kf, double ke,
                 double R, double L, double lim, double x_stop, double max_step, dict cache):
        _Drive.__init__(self, a11, ml, jp, mgl, b, pd, kf, ke, R, L, lim, 0.0, 0.0, cache)
        self.x_stop, self.max_step = x_stop, max_step

    def __call__(self, s, double dt, double voltage, double disturbance):
        if dt <= 0:
            return -1
        cdef double nf = ceil(dt / self.max_step - 1e-9)
        if nf != nf:
            raise ValueError("cannot convert float NaN to integer")
        if not nf < 9.2e18:
            raise OverflowError("cannot convert float infinity to integer")
        cdef long long n = <long long>nf
        if n < 1:
            n = 1
        cdef double h = dt / <double>n
        cdef double f[6]
        if self.inductive:
            self._factors(h, f)
        cdef double y[5]
        y[0], y[1], y[2], y[3], y[4] = s.theta, s.theta_dot, s.x, s.x_dot, s.current
        cdef double t = s.t
        cdef long long left = -1
        while n:
            n -= 1
            self._rk4(y, h, f, voltage, disturbance, 1, 1, False)
            t += h
            if not -self.x_stop < y[2] < self.x_stop:
                left = n
                break
        s.theta, s.theta_dot, s.x, s.x_dot, s.current, s.t = y[0], y[1], y[2], y[3], y[4], t
        s.stuck = s.pivot_stuck = False
        if not self.limited:
            s.current_limited = False
        elif self.inductive:
            s.current_limited = fabs(y[4]) >= self.lim
        else:
            s.current_limited = fabs((voltage - self.ke * y[3]) / self.R) >= self.lim
        return left


cdef class Step(_Drive):
    """``step(y, h, voltage, disturbance, modes) -> y_new``: :meth:`firmware_sim.plant.Plant._step_py`, one ETDRK4
    step of h [s] of the state y = (theta, theta_dot, x, x_dot, i) in fixed stick/slip ``modes`` (cart, pivot:
    0 held, else the direction of motion), with the accelerations of ``compile_accelerations``. The constants as
    :class:`_Drive`."""

    def __call__(self, tuple y, double h, double voltage, double disturbance, tuple modes):
        cdef double state[5]
        cdef double f[6]
        state[0], state[1], state[2], state[3], state[4] = y
        if self.inductive:
            self._factors(h, f)
        self._rk4(state, h, f, voltage, disturbance, modes[0], modes[1], True)
        return (state[0], state[1], state[2], state[3], state[4])


cdef tuple _phi(double z, bint all_three):
    """:func:`firmware_sim.plant.phi` (for abs(z) < 0.5 its series, the same terms in the same order); only
    phi1 unless ``all_three``."""
    cdef double out[3]
    cdef double term, total, p1, p2
    cdef int k, j
    cdef double starts[3]
    if not fabs(z) < 0.5:
        p1 = expm1(z) / z
        p2 = (p1 - 1.0) / z
        if not all_three:
            return (p1,)
        return (p1, p2, (p2 - 0.5) / z)
    starts[0], starts[1], starts[2] = 1.0, 0.5, 1.0 / 6.0
    for k in range(1, 4 if all_three else 2):
        term, total = starts[k - 1], 0.0
        for j in range(16):
            total += term
            term *= z / <double>(j + k + 1)
        out[k - 1] = total
    if not all_three:
        return (out[0],)
    return (out[0], out[1], out[2])


cdef unsigned int _CRC15_POLY = 0x4599
# firmware_sim.bus_timing's byte tables, taken by use_tables: the CRC-15 register a byte on, and bit stuffing
# 8 (7) bits on from each state (last bit * 5 + run length, 0 at the start): stuff bits * 16 + the next state
cdef unsigned short _CRC15_BYTE[256]
cdef unsigned char _STUFF8[10 * 256]
cdef unsigned char _STUFF7[10 * 128]
cdef bint _have_tables = False


def use_tables(crc15, stuff8, stuff7):
    """Take ``firmware_sim.bus_timing``'s ``_CRC15``, ``_STUFF`` and ``_STUFF7``: the bit count walks the same
    tables as its Python original (bus_timing calls this when it loads)."""
    global _have_tables
    if len(crc15) != 256 or len(stuff8) != 10 * 256 or len(stuff7) != 10 * 128:
        raise ValueError("use_tables: 256 CRC entries and 10 stuffing rows of 256 and of 128 expected")
    cdef Py_ssize_t k
    for k in range(256):
        _CRC15_BYTE[k] = crc15[k]
    for k in range(10 * 256):
        _STUFF8[k] = stuff8[k]
    for k in range(10 * 128):
        _STUFF7[k] = stuff7[k]
    _have_tables = True


cdef inline unsigned int _stuff_bit(unsigned int state, unsigned int bit, unsigned int* stuff) noexcept:
    """``firmware_sim.bus_timing._stuff_bit``: the state after one more bit; a stuff bit it needs is counted into
    ``stuff`` (after five equal bits one of the other value, which starts a run of its own)."""
    cdef unsigned int last = state // 5, run = state % 5
    run = run + 1 if run and bit == last else 1
    if run == 5:
        stuff[0] += 1
        return (1 - bit) * 5 + 1
    return bit * 5 + run


def data_frame_bits(arbitration_id, data):
    """Bits an 11-bit classic data frame with payload ``data`` (bytes-like, <= 8 bytes) occupies the bus:
    start of frame through interframe space, its real stuff bits included (longer payloads go to
    :func:`firmware_sim.bus_timing.frame_bits`). The header a bit at a time, the data and the CRC a byte at a
    time through bus_timing's tables (:func:`use_tables`)."""
    if not _have_tables:
        raise RuntimeError("firmware_sim._accel.use_tables was never called (importing firmware_sim.bus_timing does)")
    cdef bytes payload = data if type(data) is bytes else bytes(data)
    cdef Py_ssize_t n = len(payload)
    if n > 8:
        from firmware_sim.bus_timing import frame_bits
        return frame_bits(arbitration_id, payload)
    cdef const unsigned char* p = payload
    # SOF, ID, RTR, IDE, r0 (all dominant but the ID), DLC: 19 bits, most significant first
    cdef unsigned int head = (<unsigned int>(arbitration_id & 0x7FF) << 7) | <unsigned int>n
    cdef unsigned int crc = 0, bit, stuff = 0, state = 0, e
    cdef int j
    cdef Py_ssize_t m
    for j in range(18, -1, -1):
        bit = (head >> j) & 1
        crc = ((crc << 1) & 0x7FFF) ^ (_CRC15_POLY if bit ^ ((crc >> 14) & 1) else 0)
        state = _stuff_bit(state, bit, &stuff)
    for m in range(n):
        crc = ((crc << 8) & 0x7FFF) ^ _CRC15_BYTE[((crc >> 7) ^ p[m]) & 0xFF]
        e = _STUFF8[state * 256 + p[m]]
        stuff += e >> 4
        state = e & 15
    e = _STUFF8[state * 256 + (crc >> 7)]  # the CRC's 15 bits: its top 8, then its low 7
    stuff += e >> 4
    stuff += _STUFF7[(e & 15) * 128 + (crc & 0x7F)] >> 4
    return 19 + 8 * n + 15 + stuff + 13
