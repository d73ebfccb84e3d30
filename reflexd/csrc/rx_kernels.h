/* What reflexd's C extensions share (``skills/ckernels.c``, ``drivers/touch/cmodel.c``,
 * ``daemon/safety/checks.c``, ``sim_backend/csim.c``): reading numpy arrays and floats from the arguments,
 * Python's two-float max and min, and the Touch's kinematics as the Python code of
 * ``drivers/touch/model.py`` computes them, expression for expression (built without
 * floating-point contraction and with every math function a libm call, so the same
 * bits). Include after <Python.h> and <numpy/arrayobject.h>; everything here is
 * ``static inline``, so each extension keeps its own copy and no symbol is shared.
 */
#ifndef RX_KERNELS_H
#define RX_KERNELS_H

#include <math.h>
#include <string.h>

/* The data of an aligned, C-contiguous, native float64 ndarray of n values (at least
 * n with ``at_least``; writable if asked), or NULL with TypeError set. Read straight
 * from the array: no buffer export, so no allocation (numpy's buffer protocol keeps a
 * small record per exported array) and no reference taken (the arguments are the
 * caller's). */
static inline double *rx_doubles(PyObject *obj, npy_intp n, int writable, int at_least)
{
    if (PyArray_Check(obj)) {
        PyArrayObject *a = (PyArrayObject *)obj;
        npy_intp size = PyArray_SIZE(a);
        if (PyArray_TYPE(a) == NPY_DOUBLE && PyArray_IS_C_CONTIGUOUS(a) && PyArray_ISALIGNED(a)
                && PyArray_ISNOTSWAPPED(a) && (!writable || PyArray_ISWRITEABLE(a))
                && (at_least ? size >= n : size == n))
            return (double *)PyArray_DATA(a);
    }
    PyErr_Format(PyExc_TypeError, "expected a C-contiguous float64 array of %s%zd values%s",
                 at_least ? "at least " : "", (Py_ssize_t)n, writable ? ", writable" : "");
    return NULL;
}

/* n Python numbers from args[0..n-1] into out; -1 with the exception set. */
static inline int rx_floats(PyObject *const *args, int n, double *out)
{
    for (int i = 0; i < n; i++) {
        out[i] = PyFloat_AsDouble(args[i]);
        if (out[i] == -1.0 && PyErr_Occurred())
            return -1;
    }
    return 0;
}

/* Python's max(a, b) and min(a, b) for two floats: the first unless the second
 * compares greater (resp. less). */
static inline double rx_py_max(double a, double b) { return (b > a) ? b : a; }
static inline double rx_py_min(double a, double b) { return (b < a) ? b : a; }

/* The Touch's kinematic constants as TouchModel.kernel_constants()["kinematics"]
 * begins: R_device_board row-major [0..8], the device-frame offset t [9..11], l1 [12],
 * l2 [13]. */
enum { RX_R = 0, RX_T = 9, RX_L1 = 12, RX_L2 = 13 };

/* R^T j for a device-frame 3x3 j (row-major), into o (TouchModel._rotate_rows). */
static inline void rx_rotate_rows(const double *R, const double *j, double *o)
{
    /* (a, b, c), (d, e, f), (g, h, i) = R^T */
    double a = R[0], b = R[3], c = R[6];
    double d = R[1], e = R[4], f = R[7];
    double g = R[2], h = R[5], i = R[8];
    o[0] = a * j[0] + b * j[3] + c * j[6];
    o[1] = a * j[1] + b * j[4] + c * j[7];
    o[2] = a * j[2] + b * j[5] + c * j[8];
    o[3] = d * j[0] + e * j[3] + f * j[6];
    o[4] = d * j[1] + e * j[4] + f * j[7];
    o[5] = d * j[2] + e * j[5] + f * j[8];
    o[6] = g * j[0] + h * j[3] + i * j[6];
    o[7] = g * j[1] + h * j[4] + i * j[7];
    o[8] = g * j[2] + h * j[5] + i * j[8];
}

/* The sines of q (TouchModel._trig): trig = sin q1, cos q1, sin q2, cos q2, sin q3,
 * cos q3, r = l1 cos q2 + l2 sin q3. */
static inline void rx_touch_trig(const double *k, double q1, double q2, double q3, double *trig)
{
    double c2 = cos(q2), s3 = sin(q3);
    trig[0] = sin(q1);
    trig[1] = cos(q1);
    trig[2] = sin(q2);
    trig[3] = c2;
    trig[4] = s3;
    trig[5] = cos(q3);
    trig[6] = k[RX_L1] * c2 + k[RX_L2] * s3;
}

/* J (board frame, row-major) of the q whose sines trig holds (TouchModel._jacobian_trig_rows). */
static inline void rx_touch_jacobian(const double *k, const double *trig, double *J)
{
    double l1 = k[RX_L1], l2 = k[RX_L2];
    double s1 = trig[0], c1 = trig[1], s2 = trig[2], c2 = trig[3], s3 = trig[4], c3 = trig[5], r = trig[6];
    double jd[9] = {-r * c1, l1 * s2 * s1, -l2 * c3 * s1,
                    0.0, l1 * c2, l2 * s3,
                    -r * s1, -l1 * s2 * c1, l2 * c3 * c1};
    rx_rotate_rows(k + RX_R, jd, J);
}

/* dJ/dt (board frame, row-major) along qd = (w1, w2, w3) (TouchModel.jacobian_dot_trig_rows). */
static inline void rx_touch_jacobian_dot(const double *k, const double *trig, double w1, double w2, double w3,
                                         double *D)
{
    double l1 = k[RX_L1], l2 = k[RX_L2];
    double s1 = trig[0], c1 = trig[1], s2 = trig[2], c2 = trig[3], s3 = trig[4], c3 = trig[5], r = trig[6];
    double rd = -l1 * s2 * w2 + l2 * c3 * w3;
    double dd[9] = {-rd * c1 + r * s1 * w1, l1 * (c2 * s1 * w2 + s2 * c1 * w1),
                    l2 * (s3 * s1 * w3 - c3 * c1 * w1),
                    0.0, -l1 * s2 * w2, l2 * c3 * w3,
                    -rd * s1 - r * c1 * w1, -l1 * (c2 * c1 * w2 - s2 * s1 * w1),
                    -l2 * (s3 * c1 * w3 + c3 * s1 * w1)};
    rx_rotate_rows(k + RX_R, dd, D);
}

/* The tool point in the board frame (TouchModel.fk). */
static inline void rx_touch_fk(const double *k, double q1, double q2, double q3, double *p)
{
    double l1 = k[RX_L1], l2 = k[RX_L2];
    const double *R = k + RX_R, *t = k + RX_T;
    double r = l1 * cos(q2) + l2 * sin(q3);
    double dx = -r * sin(q1) - t[0];
    double dy = l1 * sin(q2) - l2 * cos(q3) + l2 - t[1];
    double dz = r * cos(q1) - l1 - t[2];
    p[0] = R[0] * dx + R[3] * dy + R[6] * dz;
    p[1] = R[1] * dx + R[4] * dy + R[7] * dz;
    p[2] = R[2] * dx + R[5] * dy + R[8] * dz;
}

/* A new (3,) or (3, 3) float64 array holding n values of v (n = 3 or 9), or NULL. */
static inline PyObject *rx_new_array(const double *v, int n)
{
    npy_intp dims[2] = {n == 9 ? 3 : n, 3};
    PyObject *o = PyArray_SimpleNew(n == 9 ? 2 : 1, dims, NPY_DOUBLE);
    if (o != NULL)
        memcpy(PyArray_DATA((PyArrayObject *)o), v, (size_t)n * sizeof(double));
    return o;
}

#endif
