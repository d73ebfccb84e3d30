/* The control tick's numeric kernels, compiled: for the 3-joint Touch the joint
 * reference (IK, J, dJ/dt and the two solves) and the TDE adaptive impedance law
 * (M, C, G, the estimate, its bound, the impedance term, the clamp); and the DMP
 * reference stepper's tick (d = 1 and 3).
 *
 * Built as the extension ``reflexd.skills._ckernels``; loaded through
 * ``reflexd.skills.kernels``, which falls back to the Python float kernels of
 * ``reflexd.skills.joint_reference`` and ``reflexd.skills.impedance`` when the
 * extension is missing (or REFLEXD_KERNELS=python).
 *
 * Bits. Every expression below is the Python kernel's, term for term and in the
 * same order of evaluation (C and Python both associate + and * to the left, and
 * unary minus binds before *), on IEEE doubles, with the same libm for sin, cos,
 * atan2, acos, sqrt and pow. The build turns floating-point contraction off
 * (-ffp-contract=off: no fused multiply-add, which would round once where Python
 * rounds twice) and the built-in math functions off (-fno-builtin: no sincos
 * fusion, no constant folding with another rounding), so the two give the same
 * bits on one machine; tests/skills/test_ckernels.py checks that on random and
 * closed-loop inputs.
 *
 * Errors. A kernel never raises: on an input the Python kernel would refuse
 * (an unreachable point, a singular Jacobian, a non-finite value) it returns a
 * code and leaves its state as it was, and the caller runs the Python kernel,
 * which raises with its message. No allocation but the returned float.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#define NPY_NO_DEPRECATED_API NPY_1_7_API_VERSION
#include <numpy/arrayobject.h>
#include <math.h>
#include <string.h>

#include "rx_kernels.h"

/* ---------------------------------------------------------- joint reference */

/* ctx layout (doubles): the device-from-board rotation R row-major [0..8], the
 * device-frame offset t [9..11], l1 [12], l2 [13], the IK's joint ranges with
 * their tolerance (base lo, hi, shoulder lo, hi, elbow lo, hi) [14..19],
 * min |det J| [20]. */
enum { JR_R = RX_R, JR_T = RX_T, JR_L1 = RX_L1, JR_L2 = RX_L2, JR_LIM = 14, JR_MINDET = 20, JR_SIZE = 21 };

/* The kernel proper: 0 when out holds q, qd, qdd; 1 when the point is not
 * reachable (out untouched); 2 when |det J| is below the limit (q written). */
static int joint_reference(const double *c, const double *pva, double *out)
{
    const double *R = c + JR_R;
    double bx = pva[0], by = pva[1], bz = pva[2];
    double px = R[0] * bx + R[1] * by + R[2] * bz + c[JR_T];
    double py = R[3] * bx + R[4] * by + R[5] * bz + c[JR_T + 1];
    double pz = R[6] * bx + R[7] * by + R[8] * bz + c[JR_T + 2];
    double l1 = c[JR_L1], l2 = c[JR_L2];
    double hx = -px, hz = pz + l1;
    double r = sqrt(hx * hx + hz * hz);
    double yv = py - l2;
    double cc = (r * r + yv * yv - l1 * l1 - l2 * l2) / (2.0 * l1 * l2);
    if (!(r >= 1e-9 && fabs(cc) <= 1.0 + 1e-12 && isfinite(cc)))
        return 1;
    double q1 = atan2(hx, hz);
    double delta = -acos(rx_py_min(1.0, rx_py_max(-1.0, cc)));
    double q2 = atan2(yv, r) - atan2(l2 * sin(delta), l1 + l2 * cos(delta));
    double q3 = q2 + delta + 0.5 * M_PI;
    double el = q3 - q2;
    const double *lim = c + JR_LIM;
    if (!(lim[0] <= q1 && q1 <= lim[1] && lim[2] <= q2 && q2 <= lim[3] && lim[4] <= el && el <= lim[5]))
        return 1;
    out[0] = q1;
    out[1] = q2;
    out[2] = q3;
    /* the sines of q, once for both Jacobians */
    double trig[7], J[9];
    rx_touch_trig(c, q1, q2, q3, trig);
    rx_touch_jacobian(c, trig, J);
    double j00 = J[0], j01 = J[1], j02 = J[2], j10 = J[3], j11 = J[4], j12 = J[5];
    double j20 = J[6], j21 = J[7], j22 = J[8];
    double k00 = j11 * j22 - j12 * j21;
    double k01 = j12 * j20 - j10 * j22;
    double k02 = j10 * j21 - j11 * j20;
    double det = j00 * k00 + j01 * k01 + j02 * k02;
    if (!(fabs(det) >= c[JR_MINDET]))
        return 2;
    double k10 = j02 * j21 - j01 * j22;
    double k11 = j00 * j22 - j02 * j20;
    double k12 = j01 * j20 - j00 * j21;
    double k20 = j01 * j12 - j02 * j11;
    double k21 = j02 * j10 - j00 * j12;
    double k22 = j00 * j11 - j01 * j10;
    double b0 = pva[3], b1 = pva[4], b2 = pva[5];
    double x0 = (k00 * b0 + k10 * b1 + k20 * b2) / det;
    double x1 = (k01 * b0 + k11 * b1 + k21 * b2) / det;
    double x2 = (k02 * b0 + k12 * b1 + k22 * b2) / det;
    out[3] = x0;
    out[4] = x1;
    out[5] = x2;
    /* dJ/dt along qd = x */
    double D[9];
    rx_touch_jacobian_dot(c, trig, x0, x1, x2, D);
    double a0 = pva[6], a1 = pva[7], a2 = pva[8];
    b0 = a0 - (D[0] * x0 + D[1] * x1 + D[2] * x2);
    b1 = a1 - (D[3] * x0 + D[4] * x1 + D[5] * x2);
    b2 = a2 - (D[6] * x0 + D[7] * x1 + D[8] * x2);
    out[6] = (k00 * b0 + k10 * b1 + k20 * b2) / det;
    out[7] = (k01 * b0 + k11 * b1 + k21 * b2) / det;
    out[8] = (k02 * b0 + k12 * b1 + k22 * b2) / det;
    return 0;
}

/* joint_reference(ctx, rows, out) -> int: rows (3, 3) tool position, velocity,
 * acceleration (board frame); out (3, 3) q, qd, qdd. The code as above. */
static PyObject *py_joint_reference(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "joint_reference(ctx, rows, out) takes 3 arguments");
        return NULL;
    }
    const double *c = rx_doubles(args[0], JR_SIZE, 0, 1);
    const double *rows = c ? rx_doubles(args[1], 9, 0, 0) : NULL;
    double *out = rows ? rx_doubles(args[2], 9, 1, 0) : NULL;
    if (out == NULL)
        return NULL;
    return PyLong_FromLong(joint_reference(c, rows, out));
}

/* --------------------------------------------------------------------- law */

/* ctx layout (doubles): gains, then the Touch's dynamic constants, then the
 * law's state (the previous tick and the torque ring). */
enum {
    P_K = 0, P_AM = 1, P_KS = 2, P_GE = 5, P_PHI = 6, P_BOUNDARY = 7, P_TDE = 8, P_TMAX = 9,
    P_HAS_KC = 12, P_KC = 13, P_KT = 16, P_EON = 19, P_EOFF = 20, P_BETA = 21, P_ALPHA = 22,
    P_PERIOD = 23, P_DELAY = 24,
    D_L1 = 25, D_C2 = 26, D_M2 = 27, D_K11 = 28, D_A2 = 29, D_B3 = 30, D_M22 = 31, D_M33 = 32,
    D_K23 = 33, D_G2 = 34, D_G3 = 35,
    S_MP = 36, S_CP = 45, S_GP = 54, S_QDP = 57, S_QDDF = 60, S_EXT = 63, S_ADP = 66, S_TAUI = 69,
    S_TICKS = 70, S_HAVE = 71, S_RING = 72
};

/* terms layout (doubles, 7 rows of 3): e, ed, r, tau_e_hat, k_imp, tau_unclamped, tau. */
enum { T_E = 0, T_ED = 3, T_R = 6, T_TH = 9, T_KIMP = 12, T_U = 15, T_TAU = 18, T_SIZE = 21 };

/* One joint's impedance term and effective gain (impedance._impedance). */
static inline void impedance(double ri, double kx, double ge, double phi, int boundary, double *ti, double *ki)
{
    double ai = fabs(ri), mag;
    if (boundary) {
        double floor_ = (ai >= phi) ? ge : ge * ai / phi;
        mag = rx_py_max(kx * ai, floor_);
    } else {
        mag = rx_py_max(kx * ai, ge);
    }
    double t = (double)((ri > 0) - (ri < 0)) * mag;
    *ti = t;
    if (ri != 0.0)
        *ki = t / ri;
    else
        *ki = boundary ? rx_py_max(kx, ge / phi) : kx;
}

/* The estimate th with its slow external part bounded (TdeImpedanceLaw._limit_external). */
static void limit_external(double *c, double *th, double stiffness, double e0, double e1, double e2)
{
    double en = sqrt(pow(e0, 2.0) + pow(e1, 2.0) + pow(e2, 2.0));
    double w, eon = c[P_EON], eoff = c[P_EOFF];
    if (en <= eon) {
        w = 1.0;
    } else if (en >= eoff) {
        w = 0.0;
    } else {
        double u = (en - eon) / (eoff - eon);
        w = 1.0 - u * u * u * (u * (6.0 * u - 15.0) + 10.0);
    }
    const double *Mp = c + S_MP, *ad = c + S_ADP;
    double ca = 1.0 - c[P_AM];
    double cv[3];
    for (int i = 0; i < 3; i++)
        cv[i] = (Mp[3 * i] * ad[0] + Mp[3 * i + 1] * ad[1] + Mp[3 * i + 2] * ad[2]) * ca;
    double beta = c[P_BETA];
    double *s = c + S_EXT;
    for (int i = 0; i < 3; i++) {
        s[i] += ((th[i] - cv[i]) - s[i]) * beta;
        double b = (c[P_KT + i] * w + c[P_KC + i]) * stiffness;
        double v = (s[i] < b) ? s[i] : b;
        th[i] -= s[i] - ((v > -b) ? v : -b);
    }
}

/* The law proper. Returns 0 (terms written, state advanced, *v = V), 1 (an input
 * is not finite: nothing written) or 2 (the torque is not finite: terms written,
 * the state as the Python kernel leaves it then). */
static int law_step(double *c, const double *q, const double *qd, const double *qdes, const double *vdes,
                    const double *ades, double stiffness, double *t, unsigned char *sat, double *v)
{
    double q0 = q[0], q1 = q[1], q2 = q[2], w0 = qd[0], w1 = qd[1], w2 = qd[2];
    double d0 = qdes[0], d1 = qdes[1], d2 = qdes[2], v0 = vdes[0], v1 = vdes[1], v2 = vdes[2];
    double a0 = ades[0], a1 = ades[1], a2 = ades[2];
    /* one test for all fifteen; only then each (a sum can overflow from finite values,
     * which the Python kernel computes on) */
    if (!isfinite(q0 + q1 + q2 + w0 + w1 + w2 + d0 + d1 + d2 + v0 + v1 + v2 + a0 + a1 + a2)) {
        const double all[15] = {q0, q1, q2, w0, w1, w2, d0, d1, d2, v0, v1, v2, a0, a1, a2};
        for (int i = 0; i < 15; i++)
            if (!isfinite(all[i]))
                return 1;
    }
    /* M, C, G of the Touch (TouchModel.dynamics_rows), q0 unused */
    double s2 = sin(q1), c2 = cos(q1), s3 = sin(q2), c3 = cos(q2);
    double l1 = c[D_L1], cm = c[D_C2], m2 = c[D_M2], a2c = c[D_A2], b3 = c[D_B3], k23 = c[D_K23];
    double r = l1 * c2 + cm * s3;
    double m11 = c[D_K11] + a2c * c2 * c2 + b3 * s3 * s3 + m2 * r * r;
    double m23 = k23 * sin(q2 - q1);
    double h2 = -a2c * s2 * c2 - m2 * l1 * r * s2;
    double h3 = b3 * s3 * c3 + m2 * cm * r * c3;
    double dd = k23 * cos(q2 - q1);
    double M[9] = {m11, 0.0, 0.0, 0.0, c[D_M22], m23, 0.0, m23, c[D_M33]};
    double C[9] = {h2 * w1 + h3 * w2, h2 * w0, h3 * w0, -h2 * w0, 0.0, dd * w2, -h3 * w0, -dd * w1, 0.0};
    double G[3] = {0.0, c[D_G2] * c2, c[D_G3] * s3};
    double k = c[P_K];
    double e[3] = {d0 - q0, d1 - q1, d2 - q2};
    double ed[3] = {v0 - w0, v1 - w1, v2 - w2};
    double rr[3] = {e[0] * k + ed[0], e[1] * k + ed[1], e[2] * k + ed[2]};
    double am = c[P_AM];
    double x[3] = {ed[0] * k + a0, ed[1] * k + a1, ed[2] * k + a2};
    double y[3] = {e[0] * k + v0, e[1] * k + v1, e[2] * k + v2};
    double u[3];
    for (int i = 0; i < 3; i++)
        u[i] = (M[3 * i] * x[0] + M[3 * i + 1] * x[1] + M[3 * i + 2] * x[2]) * am
               + (C[3 * i] * y[0] + C[3 * i + 1] * y[1] + C[3 * i + 2] * y[2]) + G[i];
    double th[3] = {0.0, 0.0, 0.0};
    double *ring = c + S_RING;
    int tau_i = (int)c[S_TAUI];
    double qddf[3] = {c[S_QDDF], c[S_QDDF + 1], c[S_QDDF + 2]};
    if (c[P_TDE] != 0.0 && c[S_HAVE] != 0.0 && c[S_TICKS] > c[P_DELAY]) {
        const double *p = c + S_QDP, *n = c + S_MP, *b = c + S_CP, *h = c + S_GP;
        double inv = 1.0 / c[P_PERIOD];
        double al = c[P_ALPHA];
        qddf[0] += ((w0 - p[0]) * inv - qddf[0]) * al;
        qddf[1] += ((w1 - p[1]) * inv - qddf[1]) * al;
        qddf[2] += ((w2 - p[2]) * inv - qddf[2]) * al;
        /* the filter's state is kept at once, as the Python kernel keeps it */
        c[S_QDDF] = qddf[0];
        c[S_QDDF + 1] = qddf[1];
        c[S_QDDF + 2] = qddf[2];
        const double *o = ring + 3 * tau_i;
        for (int i = 0; i < 3; i++)
            th[i] = o[i] - ((n[3 * i] * qddf[0] + n[3 * i + 1] * qddf[1] + n[3 * i + 2] * qddf[2]) * am
                            + (b[3 * i] * p[0] + b[3 * i + 1] * p[1] + b[3 * i + 2] * p[2]) + h[i]);
        if (c[P_HAS_KC] != 0.0)
            limit_external(c, th, stiffness, e[0], e[1], e[2]);
        u[0] += th[0];
        u[1] += th[1];
        u[2] += th[2];
    }
    double ge = c[P_GE], phi = c[P_PHI];
    int boundary = c[P_BOUNDARY] != 0.0;
    double imp[3], kimp[3];
    for (int i = 0; i < 3; i++) {
        impedance(rr[i], c[P_KS + i] * stiffness, ge, phi, boundary, &imp[i], &kimp[i]);
        u[i] += imp[i];
    }
    double vl = (rr[0] * (M[0] * rr[0] + M[1] * rr[1] + M[2] * rr[2])
                 + rr[1] * (M[3] * rr[0] + M[4] * rr[1] + M[5] * rr[2])
                 + rr[2] * (M[6] * rr[0] + M[7] * rr[1] + M[8] * rr[2]));
    double s[3];
    for (int i = 0; i < 3; i++) {
        double l = c[P_TMAX + i];
        s[i] = (u[i] < -l) ? -l : ((u[i] > l) ? l : u[i]);
    }
    for (int i = 0; i < 3; i++) {
        t[T_E + i] = e[i];
        t[T_ED + i] = ed[i];
        t[T_R + i] = rr[i];
        t[T_TH + i] = th[i];
        t[T_KIMP + i] = kimp[i];
        t[T_U + i] = u[i];
        t[T_TAU + i] = s[i];
        sat[i] = s[i] != u[i];
    }
    *v = vl;
    /* as the Python kernel: the acceleration filter and the bound's low-pass have
     * advanced, the rest of the state is kept */
    if (!(isfinite(s[0]) && isfinite(s[1]) && isfinite(s[2])))
        return 2;
    /* keep this tick for the next estimate */
    memcpy(c + S_MP, M, sizeof M);
    memcpy(c + S_CP, C, sizeof C);
    memcpy(c + S_GP, G, sizeof G);
    c[S_QDP] = w0;
    c[S_QDP + 1] = w1;
    c[S_QDP + 2] = w2;
    c[S_ADP] = a0;
    c[S_ADP + 1] = a1;
    c[S_ADP + 2] = a2;
    ring[3 * tau_i] = s[0];
    ring[3 * tau_i + 1] = s[1];
    ring[3 * tau_i + 2] = s[2];
    int ring_len = (int)c[P_DELAY] + 1;
    c[S_TAUI] = (double)((tau_i + 1) % ring_len);
    c[S_TICKS] += 1.0;
    c[S_HAVE] = 1.0;
    return 0;
}

/* law(ctx, q, qd, q_des, qd_des, qdd_des, stiffness, terms, saturated) -> float V; 1 (an input is
 * not finite); (2, V) (the torque is not finite). */
static PyObject *py_law(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 9) {
        PyErr_SetString(PyExc_TypeError,
                        "law(ctx, q, qd, q_des, qd_des, qdd_des, stiffness, terms, saturated) takes 9 arguments");
        return NULL;
    }
    double stiffness = PyFloat_AsDouble(args[6]);
    if (stiffness == -1.0 && PyErr_Occurred())
        return NULL;
    double *c = rx_doubles(args[0], S_RING + 3, 1, 1);
    if (c == NULL)
        return NULL;
    const double *in[5];
    for (int i = 0; i < 5; i++)
        if ((in[i] = rx_doubles(args[1 + i], 3, 0, 0)) == NULL)
            return NULL;
    double *t = rx_doubles(args[7], T_SIZE, 1, 0);
    if (t == NULL)
        return NULL;
    PyArrayObject *sa = PyArray_Check(args[8]) ? (PyArrayObject *)args[8] : NULL;
    if (sa == NULL || PyArray_TYPE(sa) != NPY_BOOL || PyArray_SIZE(sa) != 3 || !PyArray_IS_C_CONTIGUOUS(sa)
            || !PyArray_ISWRITEABLE(sa)) {
        PyErr_SetString(PyExc_TypeError, "saturated must be a writable C-contiguous bool array of 3 values");
        return NULL;
    }
    if (!(c[P_DELAY] >= 0.0) || PyArray_SIZE((PyArrayObject *)args[0]) < S_RING + 3 * ((npy_intp)c[P_DELAY] + 1)) {
        PyErr_SetString(PyExc_ValueError, "law: the context is shorter than its torque ring");
        return NULL;
    }
    double v = 0.0;
    int code = law_step(c, in[0], in[1], in[2], in[3], in[4], stiffness, t, (unsigned char *)PyArray_DATA(sa), &v);
    if (code == 0)
        return PyFloat_FromDouble(v);
    if (code == 1)
        return PyLong_FromLong(1);
    return Py_BuildValue("(id)", code, v);
}

/* ------------------------------------------------------------- DMP stepper */

/* ctx layout (doubles): d [0] (1 or 3), p11 [1], the last row of P [2..4], [Phi | Gam]
 * row-major (2, 3) [5..10], R^T row-major [11..19], the origin [20..22], then the state
 * x' [23..25] and v [26..28] (the first d of each). */
enum { Z_D = 0, Z_P11 = 1, Z_P2 = 2, Z_PG = 5, Z_RT = 11, Z_ORG = 20, Z_X = 23, Z_V = 26, Z_SIZE = 29 };

/* One tick of DMPStepper._step3 / _step1 on forcing row u; out (3, d). */
static void dmp_step(double *c, const double *u, double *o)
{
    double a = c[Z_P2], b = c[Z_P2 + 1], cc = c[Z_P2 + 2], p11 = c[Z_P11];
    const double *f = c + Z_PG, *rt = c + Z_RT, *org = c + Z_ORG;
    double *xs = c + Z_X, *vs = c + Z_V;
    if (c[Z_D] == 1.0) {
        double x = xs[0], v = vs[0], r = rt[0];
        o[0] = x * r + org[0];
        o[1] = (v * p11) * r;
        o[2] = (a * x + b * v + cc * u[0]) * r;
        xs[0] = f[0] * x + f[1] * v + f[2] * u[0];
        vs[0] = f[3] * x + f[4] * v + f[5] * u[0];
        return;
    }
    double x0 = xs[0], x1 = xs[1], x2 = xs[2], v0 = vs[0], v1 = vs[1], v2 = vs[2];
    double u0 = u[0], u1 = u[1], u2 = u[2];
    double w0 = v0 * p11, w1 = v1 * p11, w2 = v2 * p11;
    double y0 = a * x0 + b * v0 + cc * u0;
    double y1 = a * x1 + b * v1 + cc * u1;
    double y2 = a * x2 + b * v2 + cc * u2;
    for (int j = 0; j < 3; j++) {
        double r0 = rt[j], r1 = rt[3 + j], r2 = rt[6 + j];
        o[j] = (x0 * r0 + x1 * r1 + x2 * r2) + org[j];
        o[3 + j] = w0 * r0 + w1 * r1 + w2 * r2;
        o[6 + j] = y0 * r0 + y1 * r1 + y2 * r2;
    }
    xs[0] = f[0] * x0 + f[1] * v0 + f[2] * u0;
    xs[1] = f[0] * x1 + f[1] * v1 + f[2] * u1;
    xs[2] = f[0] * x2 + f[1] * v2 + f[2] * u2;
    vs[0] = f[3] * x0 + f[4] * v0 + f[5] * u0;
    vs[1] = f[3] * x1 + f[4] * v1 + f[5] * u1;
    vs[2] = f[3] * x2 + f[4] * v2 + f[5] * u2;
}

/* dmp_step(ctx, table, row, out) -> None: table (rows, d) C-contiguous float64, row < rows. */
static PyObject *py_dmp_step(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "dmp_step(ctx, table, row, out) takes 4 arguments");
        return NULL;
    }
    Py_ssize_t row = PyLong_AsSsize_t(args[2]);
    if (row == -1 && PyErr_Occurred())
        return NULL;
    double *c = rx_doubles(args[0], Z_SIZE, 1, 1);
    if (c == NULL)
        return NULL;
    npy_intp d = c[Z_D] == 1.0 ? 1 : (c[Z_D] == 3.0 ? 3 : 0);
    if (d == 0 || row < 0) {
        PyErr_SetString(PyExc_ValueError, "dmp_step: d must be 1 or 3 and the row >= 0");
        return NULL;
    }
    const double *table = rx_doubles(args[1], (row + 1) * d, 0, 1);
    double *out = table ? rx_doubles(args[3], 3 * d, 1, 0) : NULL;
    if (out == NULL)
        return NULL;
    dmp_step(c, table + row * d, out);
    Py_RETURN_NONE;
}

/* ------------------------------------------------------------------ module */

static PyMethodDef methods[] = {
    {"joint_reference", (PyCFunction)(void (*)(void))py_joint_reference, METH_FASTCALL,
     "joint_reference(ctx, rows, out) -> 0 | 1 (unreachable) | 2 (singular)"},
    {"law", (PyCFunction)(void (*)(void))py_law, METH_FASTCALL,
     "law(ctx, q, qd, q_des, qd_des, qdd_des, stiffness, terms, saturated) -> V | 1 | (2, V)"},
    {"dmp_step", (PyCFunction)(void (*)(void))py_dmp_step, METH_FASTCALL,
     "dmp_step(ctx, table, row, out) -> None: one DMP stepper tick (d = 1 or 3)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_ckernels",
    "Compiled joint reference and TDE impedance law of the 3-joint Touch (see reflexd.skills.kernels).",
    -1, methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__ckernels(void)
{
    import_array();
    PyObject *m = PyModule_Create(&module);
    if (m == NULL)
        return NULL;
    if (PyModule_AddIntConstant(m, "JR_SIZE", JR_SIZE) < 0 || PyModule_AddIntConstant(m, "LAW_STATE", S_RING) < 0
            || PyModule_AddIntConstant(m, "TERMS_SIZE", T_SIZE) < 0
            || PyModule_AddIntConstant(m, "DMP_SIZE", Z_SIZE) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
