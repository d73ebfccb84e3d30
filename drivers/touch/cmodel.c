/* The Touch model's per-sample arrays and its Jacobian, compiled: ``reflexd.drivers.touch._cmodel``.
 *
 * state_arrays(ctx, q1, q2, q3, w1, w2, w3) -> (q, qd, gimbal, p): four new (3,)
 * float64 arrays, q and qd of the given floats, gimbal zero and p the tool point in
 * the board frame, TouchModel.fk(q) expression for expression.
 * jacobian(ctx, q1, q2, q3) -> (3, 3): a new array, TouchModel.jacobian(q).
 * ctx: TouchModel.kernel_constants()["kinematics"]'s first 14 values (rx_kernels.h).
 * Built without floating-point contraction and with every sin and cos a libm call,
 * so the same bits as the Python code. A simulator's sample in one call instead of
 * four array constructions and the float code of fk.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#define NPY_NO_DEPRECATED_API NPY_1_7_API_VERSION
#include <numpy/arrayobject.h>

#include "rx_kernels.h"

static PyObject *py_state_arrays(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 7) {
        PyErr_SetString(PyExc_TypeError, "state_arrays(ctx, q1, q2, q3, w1, w2, w3) takes 7 arguments");
        return NULL;
    }
    const double *k = rx_doubles(args[0], 14, 0, 1);
    double v[6];
    if (k == NULL || rx_floats(args + 1, 6, v) < 0)
        return NULL;
    double p[3], zero[3] = {0.0, 0.0, 0.0};
    rx_touch_fk(k, v[0], v[1], v[2], p);
    PyObject *items[4] = {rx_new_array(v, 3), rx_new_array(v + 3, 3), rx_new_array(zero, 3), rx_new_array(p, 3)};
    PyObject *out = (items[0] && items[1] && items[2] && items[3]) ? PyTuple_New(4) : NULL;
    if (out == NULL) {
        for (int i = 0; i < 4; i++)
            Py_XDECREF(items[i]);
        return NULL;
    }
    for (int i = 0; i < 4; i++)
        PyTuple_SET_ITEM(out, i, items[i]);
    return out;
}

static PyObject *py_jacobian(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "jacobian(ctx, q1, q2, q3) takes 4 arguments");
        return NULL;
    }
    const double *k = rx_doubles(args[0], 14, 0, 1);
    double q[3];
    if (k == NULL || rx_floats(args + 1, 3, q) < 0)
        return NULL;
    double trig[7], J[9];
    rx_touch_trig(k, q[0], q[1], q[2], trig);
    rx_touch_jacobian(k, trig, J);
    return rx_new_array(J, 9);
}

static PyMethodDef methods[] = {
    {"state_arrays", (PyCFunction)(void (*)(void))py_state_arrays, METH_FASTCALL,
     "state_arrays(ctx, q1, q2, q3, w1, w2, w3) -> (q, qd, gimbal, p): a sample's arrays, p = fk(q)"},
    {"jacobian", (PyCFunction)(void (*)(void))py_jacobian, METH_FASTCALL,
     "jacobian(ctx, q1, q2, q3) -> (3, 3): the tool's Jacobian in the board frame, a new array"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_cmodel", "The Touch model's per-sample arrays and Jacobian, compiled.", -1, methods,
    NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__cmodel(void)
{
    import_array();
    return PyModule_Create(&module);
}
