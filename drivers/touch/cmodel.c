/* The Touch model's per-sample arrays and its Jacobian, compiled: ``reflexd.drivers.touch._cmodel``.
 *
 * state_arrays(ctx, q1, q2, q3, w1, w2, w3) -> (q, qd, gimbal, p): four new (3,)
 * float64 arrays, q and qd of the given floats, gimbal zero and p the tool point in
 * the board frame, TouchModel.fk(q) expression for expression (built without
 * floating-point contraction and with every sin and cos a libm call, so the same
 * bits). ctx: R_device_board row-major [0..8], the device-frame offset t [9..11],
 * l1 [12], l2 [13] (TouchModel.kernel_constants()["kinematics"]'s first 14).
 * A simulator's sample in one call instead of four array constructions and the
 * float code of fk.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#define NPY_NO_DEPRECATED_API NPY_1_7_API_VERSION
#include <numpy/arrayobject.h>
#include <math.h>

static PyObject *new3(double a, double b, double c)
{
    npy_intp n = 3;
    PyObject *o = PyArray_SimpleNew(1, &n, NPY_DOUBLE);
    if (o != NULL) {
        double *d = (double *)PyArray_DATA((PyArrayObject *)o);
        d[0] = a;
        d[1] = b;
        d[2] = c;
    }
    return o;
}

static PyObject *py_state_arrays(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 7) {
        PyErr_SetString(PyExc_TypeError, "state_arrays(ctx, q1, q2, q3, w1, w2, w3) takes 7 arguments");
        return NULL;
    }
    PyArrayObject *ca = PyArray_Check(args[0]) ? (PyArrayObject *)args[0] : NULL;
    if (ca == NULL || PyArray_TYPE(ca) != NPY_DOUBLE || !PyArray_IS_C_CONTIGUOUS(ca) || !PyArray_ISALIGNED(ca)
            || !PyArray_ISNOTSWAPPED(ca) || PyArray_SIZE(ca) < 14) {
        PyErr_SetString(PyExc_TypeError, "state_arrays: ctx must be a C-contiguous float64 array of >= 14 values");
        return NULL;
    }
    const double *c = (const double *)PyArray_DATA(ca);
    double v[6];
    for (int i = 0; i < 6; i++) {
        v[i] = PyFloat_AsDouble(args[1 + i]);
        if (v[i] == -1.0 && PyErr_Occurred())
            return NULL;
    }
    double q1 = v[0], q2 = v[1], q3 = v[2];
    double l1 = c[12], l2 = c[13];
    /* TouchModel.fk */
    double r = l1 * cos(q2) + l2 * sin(q3);
    double dx = -r * sin(q1) - c[9];
    double dy = l1 * sin(q2) - l2 * cos(q3) + l2 - c[10];
    double dz = r * cos(q1) - l1 - c[11];
    const double *R = c;
    double p0 = R[0] * dx + R[3] * dy + R[6] * dz;
    double p1 = R[1] * dx + R[4] * dy + R[7] * dz;
    double p2 = R[2] * dx + R[5] * dy + R[8] * dz;
    PyObject *q = new3(q1, q2, q3), *qd = new3(v[3], v[4], v[5]), *g = new3(0.0, 0.0, 0.0), *p = new3(p0, p1, p2);
    if (q == NULL || qd == NULL || g == NULL || p == NULL) {
        Py_XDECREF(q);
        Py_XDECREF(qd);
        Py_XDECREF(g);
        Py_XDECREF(p);
        return NULL;
    }
    PyObject *out = PyTuple_New(4);
    if (out == NULL) {
        Py_DECREF(q);
        Py_DECREF(qd);
        Py_DECREF(g);
        Py_DECREF(p);
        return NULL;
    }
    PyTuple_SET_ITEM(out, 0, q);
    PyTuple_SET_ITEM(out, 1, qd);
    PyTuple_SET_ITEM(out, 2, g);
    PyTuple_SET_ITEM(out, 3, p);
    return out;
}

/* jacobian(ctx, q1, q2, q3) -> (3, 3): a new array, TouchModel.jacobian(q) expression for
 * expression (_trig, _jacobian_trig_rows, _rotate_rows). */
static PyObject *py_jacobian(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "jacobian(ctx, q1, q2, q3) takes 4 arguments");
        return NULL;
    }
    PyArrayObject *ca = PyArray_Check(args[0]) ? (PyArrayObject *)args[0] : NULL;
    if (ca == NULL || PyArray_TYPE(ca) != NPY_DOUBLE || !PyArray_IS_C_CONTIGUOUS(ca) || !PyArray_ISALIGNED(ca)
            || !PyArray_ISNOTSWAPPED(ca) || PyArray_SIZE(ca) < 14) {
        PyErr_SetString(PyExc_TypeError, "jacobian: ctx must be a C-contiguous float64 array of >= 14 values");
        return NULL;
    }
    const double *c = (const double *)PyArray_DATA(ca);
    double q[3];
    for (int i = 0; i < 3; i++) {
        q[i] = PyFloat_AsDouble(args[1 + i]);
        if (q[i] == -1.0 && PyErr_Occurred())
            return NULL;
    }
    double l1 = c[12], l2 = c[13];
    double c2 = cos(q[1]), s3 = sin(q[2]);
    double s1 = sin(q[0]), c1 = cos(q[0]), s2 = sin(q[1]), c3 = cos(q[2]);
    double r = l1 * c2 + l2 * s3;
    double j[9] = {-r * c1, l1 * s2 * s1, -l2 * c3 * s1,
                   0.0, l1 * c2, l2 * s3,
                   -r * s1, -l1 * s2 * c1, l2 * c3 * c1};
    /* R^T j: (a, b, c), (d, e, f), (g, h, i) = R^T */
    const double *R = c;
    double a = R[0], b = R[3], cc = R[6], d = R[1], e = R[4], f = R[7], g = R[2], h = R[5], ii = R[8];
    npy_intp dims[2] = {3, 3};
    PyObject *o = PyArray_SimpleNew(2, dims, NPY_DOUBLE);
    if (o == NULL)
        return NULL;
    double *out = (double *)PyArray_DATA((PyArrayObject *)o);
    out[0] = a * j[0] + b * j[3] + cc * j[6];
    out[1] = a * j[1] + b * j[4] + cc * j[7];
    out[2] = a * j[2] + b * j[5] + cc * j[8];
    out[3] = d * j[0] + e * j[3] + f * j[6];
    out[4] = d * j[1] + e * j[4] + f * j[7];
    out[5] = d * j[2] + e * j[5] + f * j[8];
    out[6] = g * j[0] + h * j[3] + ii * j[6];
    out[7] = g * j[1] + h * j[4] + ii * j[7];
    out[8] = g * j[2] + h * j[5] + ii * j[8];
    return o;
}

static PyMethodDef methods[] = {
    {"jacobian", (PyCFunction)(void (*)(void))py_jacobian, METH_FASTCALL,
     "jacobian(ctx, q1, q2, q3) -> (3, 3): the tool's Jacobian in the board frame, a new array"},
    {"state_arrays", (PyCFunction)(void (*)(void))py_state_arrays, METH_FASTCALL,
     "state_arrays(ctx, q1, q2, q3, w1, w2, w3) -> (q, qd, gimbal, p): a sample's arrays, p = fk(q)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_cmodel", "The Touch model's per-sample arrays, compiled.", -1, methods,
    NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__cmodel(void)
{
    import_array();
    return PyModule_Create(&module);
}
