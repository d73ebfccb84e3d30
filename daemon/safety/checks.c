/* The supervisor's healthy-tick test, compiled: ``reflexd.daemon.safety._cchecks``.
 *
 * passes(limits, q, qd, gimbal, p, tau, workspace) -> bool: True only when the
 * fifteen values are finite and their sum does not overflow, |tau| is within the
 * trip limits, |qd| within the speed limits and (when ``workspace``) p inside the
 * workspace box. ``limits`` holds tau_trip (3), qd_max (3), ws_min (3), ws_max (3).
 * Any array that is not a C-contiguous float64 (3,) raises TypeError, which the supervisor takes as "not a healthy tick" and sends the
 * tick through its full checks: those, not this test, decide every trip and its
 * reason, so this test may only ever say False more often than the Python test it
 * replaces, never True where that says False. It is the same comparisons as
 * ``Supervisor._passes`` in the same order.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#define NPY_NO_DEPRECATED_API NPY_1_7_API_VERSION
#include <numpy/arrayobject.h>
#include <math.h>

#include "rx_kernels.h"

static int healthy(const double *lim, const double *q, const double *w, const double *g, const double *p,
                   const double *t, int workspace)
{
    if (!isfinite(q[0] + q[1] + q[2] + w[0] + w[1] + w[2] + g[0] + g[1] + g[2] + p[0] + p[1] + p[2]
                  + t[0] + t[1] + t[2]))
        return 0;
    if (fabs(t[0]) > lim[0] || fabs(t[1]) > lim[1] || fabs(t[2]) > lim[2])
        return 0;
    if (fabs(w[0]) > lim[3] || fabs(w[1]) > lim[4] || fabs(w[2]) > lim[5])
        return 0;
    if (workspace && (p[0] < lim[6] || p[1] < lim[7] || p[2] < lim[8]
                      || p[0] > lim[9] || p[1] > lim[10] || p[2] > lim[11]))
        return 0;
    return 1;
}

static PyObject *py_passes(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 7) {
        PyErr_SetString(PyExc_TypeError, "passes(limits, q, qd, gimbal, p, tau, workspace) takes 7 arguments");
        return NULL;
    }
    int workspace = PyObject_IsTrue(args[6]);
    if (workspace < 0)
        return NULL;
    const double *v[6];
    for (int i = 0; i < 6; i++)
        if ((v[i] = rx_doubles(args[i], i == 0 ? 12 : 3, 0, 0)) == NULL)
            return NULL;
    return PyBool_FromLong(healthy(v[0], v[1], v[2], v[3], v[4], v[5], workspace));
}

static PyMethodDef methods[] = {
    {"passes", (PyCFunction)(void (*)(void))py_passes, METH_FASTCALL,
     "passes(limits, q, qd, gimbal, p, tau, workspace) -> bool: the supervisor's healthy-tick test"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_cchecks", "The supervisor's healthy-tick test, compiled.", -1, methods,
    NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__cchecks(void)
{
    import_array();
    return PyModule_Create(&module);
}
