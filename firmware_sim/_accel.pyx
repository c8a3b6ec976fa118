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
    """What both plant kernels share: the constants of the equations and the drive, the current's clamp and the
    electrical factors of a step (the plant's own cache first).

    The coefficients (a11 [kg], ml [kg m], jp [kg m^2], mgl [N m], b [N s/m]), pivot damping [N m s/rad],
    force per ampere kf [N/A], back-EMF per speed ke [V s/m], R [ohm], L [H] (0: quasi-static current), the
    current limit [A] (not > 0: none). ``cache`` is the plant's dict of electrical factors by h
    (``Plant._phi_cache``): looked up first, and what is computed here goes into it.
    """

    cdef double a11, ml, jp, mgl, b, pd, kf, ke, R, L, lim
    cdef bint inductive, limited
    cdef dict cache

    def __init__(self, double a11, double ml, double jp, double mgl, double b, double pd, double kf, double ke,
                 double R, double L, double lim, dict cache):
        self.a11, self.ml, self.jp, self.mgl, self.b, self.pd = a11, ml, jp, mgl, b, pd
        self.kf, self.ke, self.R, self.L, self.lim = kf, ke, R, L, lim
        self.inductive, self.limited = L > 0, lim > 0
        self.cache = cache

    cdef tuple _factors(self, double h):
        """``Plant._phis(h)``: the cached factors, or computed (and cached) here."""
        got = self.cache.get(h)
        if got is None:
            return self._phis(h)
        return got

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

    cdef inline double _clamp(self, double value):
        if not self.limited:
            return value
        if not value <= self.lim:
            return self.lim
        if value < -self.lim:
            return -self.lim
        return value



cdef class FreeRun(_Drive):
    """``run(s, dt, voltage, disturbance) -> substeps left`` on a :class:`~firmware_sim.plant.PlantState`: the
    generated ``run`` of :func:`~firmware_sim.plant.free_step_source`. The constants as :class:`_Drive`, then the
    half travel x_stop [m] and the substep bound max_step [s]."""

    cdef double x_stop, max_step

    def __init__(self, double a11, double ml, double jp, double mgl, double b, double pd, double kf, double ke,
                 double R, double L, double lim, double x_stop, double max_step, dict cache):
        _Drive.__init__(self, a11, ml, jp, mgl, b, pd, kf, ke, R, L, lim, cache)
        self.x_stop, self.max_step = x_stop, max_step

    @cython.cdivision(True)  # det > 0: M > 0 and J > 0 (params.validate), so (M + m)(J + m l^2) > (m l)^2
    cdef inline void _slopes(self, double th, double w, double v, double i, double disturbance, double* a,
                             double* b) noexcept:
        """The accelerations (theta_dd, x_dd) at one RK4 stage, as the generated stage computes them."""
        cdef double sn = sin(th)
        cdef double r1 = self.kf * i + disturbance - self.b * v + self.ml * w * w * sn
        cdef double r2 = self.mgl * sn - self.pd * w
        cdef double a12 = self.ml * cos(th)
        cdef double det = self.a11 * self.jp - a12 * a12
        a[0], b[0] = (self.a11 * r2 - a12 * r1) / det, (self.jp * r1 - a12 * r2) / det

    cdef inline double _quasi(self, double voltage, double v):
        return self._clamp((voltage - self.ke * v) / self.R)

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
        cdef double hh2 = 0.5 * h
        cdef double e2 = 0.0, p1h = 0.0, ez = 0.0, c1 = 0.0, c23 = 0.0, c4 = 0.0, hh = 0.0
        if self.inductive:
            e2, p1h, ez, c1, c23, c4 = self._factors(h)
            hh = hh2 * p1h
        cdef double ke = self.ke, L = self.L, x_stop = self.x_stop
        cdef bint inductive = self.inductive
        cdef double th = s.theta, w = s.theta_dot, x = s.x, v = s.x_dot, i = s.current, t = s.t
        cdef double a1, b1, a2, b2, a3, b3, a4, b4
        cdef double th2, w2, v2, i2, th3, w3, v3, i3, th4, w4, v4, i4, n1 = 0.0, n2, n3, n4, k, v_new, i_new
        cdef double th_new, w_new, x_new
        cdef long long left = -1
        while n:
            n -= 1
            if not inductive:
                i = self._quasi(voltage, v)
            self._slopes(th, w, v, i, disturbance, &a1, &b1)

            th2, w2, v2 = th + hh2 * w, w + hh2 * a1, v + hh2 * b1
            if inductive:
                n1 = (voltage - ke * v) / L
                i2 = self._clamp(e2 * i + hh * n1)
            else:
                i2 = self._quasi(voltage, v2)
            self._slopes(th2, w2, v2, i2, disturbance, &a2, &b2)

            th3, w3, v3 = th + hh2 * w2, w + hh2 * a2, v + hh2 * b2
            if inductive:
                n2 = (voltage - ke * v2) / L
                i3 = self._clamp(e2 * i + hh * n2)
            else:
                i3 = self._quasi(voltage, v3)
            self._slopes(th3, w3, v3, i3, disturbance, &a3, &b3)

            th4, w4, v4 = th + h * w3, w + h * a3, v + h * b3
            if inductive:
                n3 = (voltage - ke * v3) / L
                i4 = self._clamp(e2 * i2 + hh * (2.0 * n3 - n1))
            else:
                i4 = self._quasi(voltage, v4)
            self._slopes(th4, w4, v4, i4, disturbance, &a4, &b4)

            k = h / 6.0
            v_new = v + k * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
            if inductive:
                n4 = (voltage - ke * v4) / L
                i_new = self._clamp(ez * i + h * (c1 * n1 + c23 * (n2 + n3) + c4 * n4))
            else:
                i_new = self._quasi(voltage, v_new)
            th_new = th + k * (w + 2.0 * w2 + 2.0 * w3 + w4)
            w_new = w + k * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
            x_new = x + k * (v + 2.0 * v2 + 2.0 * v3 + v4)
            th, w, x, v, i = th_new, w_new, x_new, v_new, i_new
            t += h
            if not -x_stop < x < x_stop:
                left = n
                break
        s.theta, s.theta_dot, s.x, s.x_dot, s.current, s.t = th, w, x, v, i, t
        s.stuck = s.pivot_stuck = False
        if not self.limited:
            s.current_limited = False
        elif inductive:
            s.current_limited = fabs(i) >= self.lim
        else:
            s.current_limited = fabs((voltage - ke * v) / self.R) >= self.lim
        return left


cdef class Step(_Drive):
    """``step(y, h, voltage, disturbance, modes) -> y_new``: :meth:`firmware_sim.plant.Plant._step_py`, one ETDRK4
    step of h [s] of the state y = (theta, theta_dot, x, x_dot, i) in fixed stick/slip ``modes`` (cart, pivot:
    0 held, else the direction of motion), with the accelerations of ``compile_accelerations``. The constants as
    :class:`_Drive`, then the cart's coulomb force [N] and the pivot's coulomb torque [N m]."""

    cdef double coulomb, pc
    cdef bint quasi_static

    def __init__(self, double a11, double ml, double jp, double mgl, double b, double pd, double kf, double ke,
                 double R, double L, double lim, double coulomb, double pc, dict cache):
        _Drive.__init__(self, a11, ml, jp, mgl, b, pd, kf, ke, R, L, lim, cache)
        self.coulomb, self.pc = coulomb, pc
        self.quasi_static = L == 0

    cdef inline void _mech(self, double th, double w, double v, double i, double voltage, double disturbance,
                           int cart, int pivot, double* a, double* b):
        """The accelerations (theta_dd, x_dd) in the modes (cart, pivot), as ``compile_accelerations``' accel."""
        if self.quasi_static:
            i = self._clamp((voltage - self.ke * v) / self.R)
        cdef double sn = sin(th)
        cdef double r1 = self.kf * i + disturbance - self.b * v + self.ml * w * w * sn
        cdef double r2 = self.mgl * sn - self.pd * w
        cdef double a12 = self.ml * cos(th)
        cdef double det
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

    def __call__(self, tuple y, double h, double voltage, double disturbance, tuple modes):
        cdef int cart = modes[0], pivot = modes[1]
        cdef double th = y[0], w = y[1], x = y[2], v = y[3], i = y[4]
        cdef double a1, b1, a2, b2, a3, b3, a4, b4, th2, w2, v2, i2, th3, w3, v3, i3, th4, w4, v4, i4
        cdef double e2 = 0.0, p1h = 0.0, ez = 0.0, c1 = 0.0, c23 = 0.0, c4 = 0.0, hh = 0.0
        cdef double n1 = 0.0, n2 = 0.0, n3 = 0.0, n4, k, v_new, i_new
        cdef double ke = self.ke, L = self.L
        cdef bint inductive = self.inductive
        self._mech(th, w, v, i, voltage, disturbance, cart, pivot, &a1, &b1)
        cdef double hh2 = 0.5 * h
        th2, w2, v2 = th + hh2 * w, w + hh2 * a1, v + hh2 * b1
        if inductive:
            e2, p1h, ez, c1, c23, c4 = self._factors(h)
            hh = hh2 * p1h
            n1 = (voltage - ke * v) / L
            i2 = self._clamp(e2 * i + hh * n1)
        else:
            i2 = i
        self._mech(th2, w2, v2, i2, voltage, disturbance, cart, pivot, &a2, &b2)
        th3, w3, v3 = th + hh2 * w2, w + hh2 * a2, v + hh2 * b2
        if inductive:
            n2 = (voltage - ke * v2) / L
            i3 = self._clamp(e2 * i + hh * n2)
        else:
            i3 = i
        self._mech(th3, w3, v3, i3, voltage, disturbance, cart, pivot, &a3, &b3)
        th4, w4, v4 = th + h * w3, w + h * a3, v + h * b3
        if inductive:
            n3 = (voltage - ke * v3) / L
            i4 = self._clamp(e2 * i2 + hh * (2.0 * n3 - n1))
        else:
            i4 = i
        self._mech(th4, w4, v4, i4, voltage, disturbance, cart, pivot, &a4, &b4)
        k = h / 6.0
        v_new = v + k * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
        if inductive:
            n4 = (voltage - ke * v4) / L
            i_new = ez * i + h * (c1 * n1 + c23 * (n2 + n3) + c4 * n4)
        else:
            i_new = (voltage - ke * v_new) / self.R
        i_new = self._clamp(i_new)
        return (th + k * (w + 2.0 * w2 + 2.0 * w3 + w4), w + k * (a1 + 2.0 * a2 + 2.0 * a3 + a4),
                x + k * (v + 2.0 * v2 + 2.0 * v3 + v4), v_new, i_new)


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


def data_frame_bits(arbitration_id, data):
    """Bits an 11-bit classic data frame with payload ``data`` (bytes-like, <= 8 bytes) occupies the bus:
    start of frame through interframe space, its real stuff bits included (longer payloads go to
    :func:`firmware_sim.bus_timing.frame_bits`)."""
    cdef bytes payload = data if type(data) is bytes else bytes(data)
    cdef Py_ssize_t n = len(payload)
    if n > 8:
        from firmware_sim.bus_timing import frame_bits
        return frame_bits(arbitration_id, payload)
    cdef const unsigned char* p = payload
    # SOF, ID, RTR, IDE, r0 (all dominant but the ID), DLC: 19 bits, most significant first
    cdef unsigned long long head = (<unsigned long long>(arbitration_id & 0x7FF) << 7) | <unsigned long long>n
    cdef unsigned int crc = 0, bit, last = 0, run = 0, stuff = 0
    cdef int j, b
    cdef Py_ssize_t m
    # the stuffed part: header, data, then the CRC (computed over header and data first)
    for j in range(18, -1, -1):
        bit = (head >> j) & 1
        crc = ((crc << 1) & 0x7FFF) ^ (_CRC15_POLY if bit ^ ((crc >> 14) & 1) else 0)
    for m in range(n):
        for j in range(7, -1, -1):
            bit = (p[m] >> j) & 1
            crc = ((crc << 1) & 0x7FFF) ^ (_CRC15_POLY if bit ^ ((crc >> 14) & 1) else 0)
    for b in range(19 + 8 * n + 15):
        if b < 19:
            bit = (head >> (18 - b)) & 1
        elif b < 19 + 8 * n:
            bit = (p[(b - 19) >> 3] >> (7 - ((b - 19) & 7))) & 1
        else:
            bit = (crc >> (14 - (b - 19 - 8 * n))) & 1
        if run and bit == last:
            run += 1
        else:
            last, run = bit, 1
        if run == 5:  # a stuff bit of the other value, which starts a run of its own
            stuff += 1
            last, run = 1 - bit, 1
    return 19 + 8 * n + 15 + stuff + 13
