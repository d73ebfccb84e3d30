/* The simulated Touch's physics step, compiled: ``reflexd.sim_backend._csim``.
 *
 * Stepper(set_motors, step, get_states, body, joints, mode, client, tau_max,
 *         friction_b, friction_c, friction_width)
 *     holds PyBullet's three functions (setJointMotorControlArray, stepSimulation,
 *     getJointStates) with their arguments built once, and the arm's torque limits
 *     and friction constants (three floats each, and the tanh width).
 * Stepper.step(tau, qd_true) -> (q_true, qd_true)
 *     one write of SimArm after its boundary check: the command saturated at the
 *     limits, the friction of the true joint velocity ``qd_true`` (three floats)
 *     subtracted, the device torques mapped onto the serial URDF joints, the motor
 *     command, one physics step and the joint-state read, mapped back to the device
 *     joints: two new lists of three floats. ``tau``: the accepted command, three
 *     numbers (a float64 array, read in place when contiguous).
 *
 * Stepper.enable_sample(cls, fields, kinematics, tau_tolerance, rate_hz)
 *     arms write(): ``cls`` the sample's class (ArmState) and ``fields`` its six
 *     slot descriptors in ArmState.trusted's order (the sample is made as trusted
 *     makes it: a bare instance, every slot set), ``kinematics`` the model's 14
 *     constants of fk (TouchModel.sample_constants()), ``tau_tolerance`` the
 *     boundary check's relative slack (drivers.arm), ``rate_hz`` the step rate.
 * Stepper.write(tau, qd_true, step) -> (state, q_true, qd_true, p_true) | None
 *     a whole write of an arm with an ideal sensor and nothing pushing: the boundary
 *     check's acceptance (check_torque's test on a float64 (3,) array: |tau_i| <=
 *     tau_max_i * tolerance, NaN failing it), then step(), then the sample of the
 *     true state stamped ``int(round(step * 1e9 / rate_hz))`` (q, qd, a zero gimbal,
 *     p = fk(q), buttons 0) and the true tool point as a list. None, with nothing done, for a command the
 *     test does not accept (a list, another dtype or shape, a NaN, an excess): the
 *     caller's Python boundary check then refuses or takes it.
 *
 * The arithmetic is SimArm._write's and _sample's Python float code expression for
 * expression, built without floating-point contraction and with tanh a libm call,
 * so the same bits. It saves the interpreter's work around the three calls, not the
 * calls: PyBullet is called through its own Python functions, with the same
 * arguments, so the physics is PyBullet's exactly. A PyBullet error propagates.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#define NPY_NO_DEPRECATED_API NPY_1_7_API_VERSION
#include <numpy/arrayobject.h>

#include "rx_kernels.h"

typedef struct {
    PyObject_HEAD
    PyObject *set_motors, *step, *get_states;
    PyObject *motor_args, *motor_kwargs, *step_args, *state_args, *forces_key;
    PyObject *state_cls, *fields[6];
    double tau_max[3], fric_b[3], fric_c[3], fric_w, tau_tol, kin[14], rate_hz;
} Stepper;

static void stepper_dealloc(Stepper *self)
{
    Py_XDECREF(self->set_motors);
    Py_XDECREF(self->step);
    Py_XDECREF(self->get_states);
    Py_XDECREF(self->motor_args);
    Py_XDECREF(self->motor_kwargs);
    Py_XDECREF(self->step_args);
    Py_XDECREF(self->state_args);
    Py_XDECREF(self->forces_key);
    Py_XDECREF(self->state_cls);
    for (int i = 0; i < 6; i++)
        Py_XDECREF(self->fields[i]);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* three floats of a sequence into out; -1 with the exception set (naming `what`) */
static int three_floats(PyObject *obj, double *out, const char *what)
{
    PyObject *seq = PySequence_Fast(obj, what);
    if (seq == NULL)
        return -1;
    if (PySequence_Fast_GET_SIZE(seq) != 3) {
        Py_DECREF(seq);
        PyErr_Format(PyExc_ValueError, "%s: three values expected", what);
        return -1;
    }
    for (int i = 0; i < 3; i++) {
        out[i] = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(seq, i));
        if (out[i] == -1.0 && PyErr_Occurred()) {
            Py_DECREF(seq);
            return -1;
        }
    }
    Py_DECREF(seq);
    return 0;
}

static int stepper_init(Stepper *self, PyObject *args, PyObject *kwds)
{
    PyObject *set_motors, *step, *get_states, *body, *joints, *mode, *client, *tau_max, *fb, *fc;
    double fw;
    if (kwds != NULL && PyDict_GET_SIZE(kwds)) {
        PyErr_SetString(PyExc_TypeError, "Stepper takes positional arguments only");
        return -1;
    }
    if (!PyArg_ParseTuple(args, "OOOOOOOOOOd:Stepper", &set_motors, &step, &get_states, &body, &joints,
                          &mode, &client, &tau_max, &fb, &fc, &fw))
        return -1;
    if (!PyCallable_Check(set_motors) || !PyCallable_Check(step) || !PyCallable_Check(get_states)) {
        PyErr_SetString(PyExc_TypeError, "Stepper: the three PyBullet functions must be callable");
        return -1;
    }
    if (three_floats(tau_max, self->tau_max, "tau_max") < 0 || three_floats(fb, self->fric_b, "friction_b") < 0
            || three_floats(fc, self->fric_c, "friction_c") < 0)
        return -1;
    self->fric_w = fw;
    PyObject *joint_list = PySequence_List(joints);
    if (joint_list == NULL)
        return -1;
    if (PyList_GET_SIZE(joint_list) != 3) {
        Py_DECREF(joint_list);
        PyErr_SetString(PyExc_ValueError, "joints: three joint indices expected");
        return -1;
    }
    Py_INCREF(set_motors);
    Py_INCREF(step);
    Py_INCREF(get_states);
    Py_XSETREF(self->set_motors, set_motors);
    Py_XSETREF(self->step, step);
    Py_XSETREF(self->get_states, get_states);
    Py_XSETREF(self->motor_args, PyTuple_Pack(3, body, joint_list, mode));
    Py_XSETREF(self->step_args, PyTuple_Pack(1, client));
    Py_XSETREF(self->state_args, PyTuple_Pack(3, body, joint_list, client));
    Py_XSETREF(self->forces_key, PyUnicode_InternFromString("forces"));
    Py_XSETREF(self->motor_kwargs, PyDict_New());
    Py_DECREF(joint_list);
    if (!self->motor_args || !self->step_args || !self->state_args || !self->forces_key || !self->motor_kwargs)
        return -1;
    if (PyDict_SetItem(self->motor_kwargs, self->forces_key, Py_None) < 0
            || PyDict_SetItemString(self->motor_kwargs, "physicsClientId", client) < 0)
        return -1;
    return 0;
}

/* the position and velocity of one joint-state tuple */
static int joint_state(PyObject *states, Py_ssize_t i, double *pos, double *vel)
{
    PyObject *s = PyTuple_GET_ITEM(states, i);
    if (!PyTuple_Check(s) || PyTuple_GET_SIZE(s) < 2) {
        PyErr_SetString(PyExc_TypeError, "getJointStates: a joint's state is not a tuple (position, velocity, ...)");
        return -1;
    }
    *pos = PyFloat_AsDouble(PyTuple_GET_ITEM(s, 0));
    if (*pos == -1.0 && PyErr_Occurred())
        return -1;
    *vel = PyFloat_AsDouble(PyTuple_GET_ITEM(s, 1));
    if (*vel == -1.0 && PyErr_Occurred())
        return -1;
    return 0;
}

static PyObject *list3(double a, double b, double c)
{
    PyObject *l = PyList_New(3);
    if (l == NULL)
        return NULL;
    double v[3] = {a, b, c};
    for (Py_ssize_t i = 0; i < 3; i++) {
        PyObject *f = PyFloat_FromDouble(v[i]);
        if (f == NULL) {
            Py_DECREF(l);
            return NULL;
        }
        PyList_SET_ITEM(l, i, f);
    }
    return l;
}

/* saturation, friction, the motor command, one step and the joint-state read:
 * the true state after the step in q[3], qd[3] (device joints); -1 with the
 * exception set */
static int physics_step(Stepper *self, double *t, const double *w, double *q, double *qd)
{
    const double *m = self->tau_max;
    /* the amplifiers saturate (SimArm._write: min(max(t, -m), m) when any is outside) */
    if (!(-m[0] <= t[0] && t[0] <= m[0] && -m[1] <= t[1] && t[1] <= m[1] && -m[2] <= t[2] && t[2] <= m[2])) {
        for (int i = 0; i < 3; i++)
            t[i] = rx_py_min(rx_py_max(t[i], -m[i]), m[i]);
    }
    const double *b = self->fric_b, *c = self->fric_c;
    double fw = self->fric_w;
    for (int i = 0; i < 3; i++)
        t[i] -= b[i] * w[i] + c[i] * tanh(w[i] / fw);
    /* device torques -> serial (URDF) joint torques: tau_serial = T^T tau_dev */
    PyObject *forces = list3(t[0], t[1] + t[2], t[2]);
    if (forces == NULL)
        return -1;
    int err = PyDict_SetItem(self->motor_kwargs, self->forces_key, forces);
    Py_DECREF(forces);
    if (err < 0)
        return -1;
    PyObject *r = PyObject_Call(self->set_motors, self->motor_args, self->motor_kwargs);
    /* drop the command list now: the dict must not keep the tick's floats alive */
    if (PyDict_SetItem(self->motor_kwargs, self->forces_key, Py_None) < 0) {
        Py_XDECREF(r);
        return -1;
    }
    if (r == NULL)
        return -1;
    Py_DECREF(r);
    r = PyObject_Call(self->step, self->step_args, NULL);
    if (r == NULL)
        return -1;
    Py_DECREF(r);
    PyObject *states = PyObject_Call(self->get_states, self->state_args, NULL);
    if (states == NULL)
        return -1;
    double q1, v1, q2, v2, q3, v3;
    if (!PyTuple_Check(states) || PyTuple_GET_SIZE(states) != 3) {
        Py_DECREF(states);
        PyErr_SetString(PyExc_TypeError, "getJointStates: three joint states expected");
        return -1;
    }
    if (joint_state(states, 0, &q1, &v1) < 0 || joint_state(states, 1, &q2, &v2) < 0
            || joint_state(states, 2, &q3, &v3) < 0) {
        Py_DECREF(states);
        return -1;
    }
    Py_DECREF(states);
    /* serial elbow -> the device's absolute q3 */
    q[0] = q1; q[1] = q2; q[2] = q2 + q3;
    qd[0] = v1; qd[1] = v2; qd[2] = v2 + v3;
    return 0;
}

/* a tuple of the n new references in items (all released when one is NULL) */
static PyObject *tuple_of(PyObject **items, int n)
{
    PyObject *out = NULL;
    int ok = 1;
    for (int i = 0; i < n; i++)
        ok = ok && items[i] != NULL;
    if (ok)
        out = PyTuple_New(n);
    if (out == NULL) {
        for (int i = 0; i < n; i++)
            Py_XDECREF(items[i]);
        return NULL;
    }
    for (int i = 0; i < n; i++)
        PyTuple_SET_ITEM(out, i, items[i]);
    return out;
}

static PyObject *stepper_step(Stepper *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "step(tau, qd_true) takes 2 arguments");
        return NULL;
    }
    if (self->set_motors == NULL) {
        PyErr_SetString(PyExc_RuntimeError, "Stepper used before __init__");
        return NULL;
    }
    double t[3], w[3], q[3], qd[3];
    const double *td = NULL;
    if (PyArray_Check(args[0])) {
        td = rx_doubles(args[0], 3, 0, 0);
        if (td == NULL)
            PyErr_Clear();  /* not a contiguous float64 (3,): read it as a sequence */
    }
    if (td != NULL)
        memcpy(t, td, sizeof t);
    else if (three_floats(args[0], t, "tau") < 0)
        return NULL;
    if (three_floats(args[1], w, "qd_true") < 0)
        return NULL;
    if (physics_step(self, t, w, q, qd) < 0)
        return NULL;
    PyObject *items[2] = {list3(q[0], q[1], q[2]), list3(qd[0], qd[1], qd[2])};
    return tuple_of(items, 2);
}

static PyObject *stepper_enable_sample(Stepper *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 5) {
        PyErr_SetString(PyExc_TypeError,
                        "enable_sample(cls, fields, kinematics, tau_tolerance, rate_hz) takes 5 arguments");
        return NULL;
    }
    if (!PyType_Check(args[0])) {
        PyErr_SetString(PyExc_TypeError, "enable_sample: cls must be a class");
        return NULL;
    }
    PyObject *fields = PySequence_Fast(args[1], "enable_sample: fields must be a sequence");
    if (fields == NULL)
        return NULL;
    if (PySequence_Fast_GET_SIZE(fields) != 6) {
        Py_DECREF(fields);
        PyErr_SetString(PyExc_ValueError, "enable_sample: six field descriptors expected");
        return NULL;
    }
    for (int i = 0; i < 6; i++) {
        PyObject *d = PySequence_Fast_GET_ITEM(fields, i);
        if (Py_TYPE(d)->tp_descr_set == NULL) {
            Py_DECREF(fields);
            PyErr_SetString(PyExc_TypeError, "enable_sample: a field is not a settable slot descriptor");
            return NULL;
        }
    }
    const double *k = rx_doubles(args[2], 14, 0, 0);
    double tol = k ? PyFloat_AsDouble(args[3]) : -1.0;
    double rate = (k && !PyErr_Occurred()) ? PyFloat_AsDouble(args[4]) : -1.0;
    if (k == NULL || PyErr_Occurred()) {
        Py_DECREF(fields);
        return NULL;
    }
    memcpy(self->kin, k, sizeof self->kin);
    self->tau_tol = tol;
    self->rate_hz = rate;
    for (int i = 0; i < 6; i++) {
        PyObject *d = PySequence_Fast_GET_ITEM(fields, i);
        Py_INCREF(d);
        Py_XSETREF(self->fields[i], d);
    }
    Py_DECREF(fields);
    Py_INCREF(args[0]);
    Py_XSETREF(self->state_cls, args[0]);
    Py_RETURN_NONE;
}

/* Python's round(x) of a float, to an int: to the nearest, halves to even */
static PyObject *py_round(double x)
{
    double r = round(x);
    if (fabs(x - r) == 0.5)
        r = 2.0 * round(x / 2.0);
    return PyLong_FromDouble(r);
}

/* ArmState.trusted(values...): a bare instance with its six slots set */
static PyObject *trusted_state(Stepper *self, PyObject **values)
{
    PyTypeObject *cls = (PyTypeObject *)self->state_cls;
    PyObject *s = cls->tp_alloc(cls, 0);
    if (s == NULL)
        return NULL;
    for (int i = 0; i < 6; i++) {
        PyObject *d = self->fields[i];
        if (Py_TYPE(d)->tp_descr_set(d, s, values[i]) < 0) {
            Py_DECREF(s);
            return NULL;
        }
    }
    return s;
}

static PyObject *stepper_write(Stepper *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "write(tau, qd_true, step) takes 3 arguments");
        return NULL;
    }
    if (self->set_motors == NULL || self->state_cls == NULL) {
        PyErr_SetString(PyExc_RuntimeError, "Stepper.write used before __init__ and enable_sample");
        return NULL;
    }
    /* check_torque's fast path: an ndarray (exactly), native float64, shape (3,) */
    PyObject *obj = args[0];
    if (Py_TYPE(obj) != &PyArray_Type)
        Py_RETURN_NONE;
    PyArrayObject *a = (PyArrayObject *)obj;
    if (PyArray_NDIM(a) != 1 || PyArray_DIM(a, 0) != 3 || PyArray_TYPE(a) != NPY_DOUBLE
            || !PyArray_ISNOTSWAPPED(a) || !PyArray_IS_C_CONTIGUOUS(a) || !PyArray_ISALIGNED(a))
        Py_RETURN_NONE;
    double t[3], w[3], q[3], qd[3];
    memcpy(t, PyArray_DATA(a), sizeof t);
    const double *m = self->tau_max;
    double tol = self->tau_tol;
    /* NaN and infinities fail these comparisons, as they fail check_torque's */
    if (!(fabs(t[0]) <= m[0] * tol && fabs(t[1]) <= m[1] * tol && fabs(t[2]) <= m[2] * tol))
        Py_RETURN_NONE;
    if (three_floats(args[1], w, "qd_true") < 0)
        return NULL;
    long long step = PyLong_AsLongLong(args[2]);
    if (step == -1 && PyErr_Occurred())
        return NULL;
    if (physics_step(self, t, w, q, qd) < 0)
        return NULL;
    /* the ideal sensor's sample: q, qd, a zero gimbal, p = fk(q) (TouchModel.sample_arrays) */
    double p[3], zero[3] = {0.0, 0.0, 0.0};
    rx_touch_fk(self->kin, q[0], q[1], q[2], p);
    PyObject *arrays[4] = {rx_new_array(q, 3), rx_new_array(qd, 3), rx_new_array(zero, 3), rx_new_array(p, 3)};
    if (!arrays[0] || !arrays[1] || !arrays[2] || !arrays[3]) {
        for (int i = 0; i < 4; i++)
            Py_XDECREF(arrays[i]);
        return NULL;
    }
    /* SimArm._take_sample's stamp: int(round(step * 1e9 / rate_hz)) */
    PyObject *stamp = py_round((double)step * 1e9 / self->rate_hz);
    PyObject *buttons = stamp ? PyLong_FromLong(0) : NULL;
    PyObject *values[6] = {stamp, arrays[0], arrays[1], arrays[2], buttons, arrays[3]};
    PyObject *state = buttons ? trusted_state(self, values) : NULL;
    Py_XDECREF(stamp);
    Py_XDECREF(buttons);
    for (int i = 0; i < 4; i++)
        Py_DECREF(arrays[i]);
    if (state == NULL)
        return NULL;
    PyObject *items[4] = {state, list3(q[0], q[1], q[2]), list3(qd[0], qd[1], qd[2]), list3(p[0], p[1], p[2])};
    return tuple_of(items, 4);
}

static PyMethodDef stepper_methods[] = {
    {"step", (PyCFunction)(void (*)(void))stepper_step, METH_FASTCALL,
     "step(tau, qd_true) -> (q_true, qd_true): saturation, friction, motor command, physics step, state read"},
    {"enable_sample", (PyCFunction)(void (*)(void))stepper_enable_sample, METH_FASTCALL,
     "enable_sample(cls, fields, kinematics, tau_tolerance, rate_hz): arm write() (an ideal sensor's sample)"},
    {"write", (PyCFunction)(void (*)(void))stepper_write, METH_FASTCALL,
     "write(tau, qd_true, step) -> (state, q_true, qd_true, p_true) | None: a whole write"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject StepperType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "reflexd.sim_backend._csim.Stepper",
    .tp_basicsize = sizeof(Stepper),
    .tp_dealloc = (destructor)stepper_dealloc,
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "The simulated Touch's write: saturation, friction, motor command, step, state read.",
    .tp_methods = stepper_methods,
    .tp_init = (initproc)stepper_init,
    .tp_new = PyType_GenericNew,
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_csim", "The simulated Touch's physics step, compiled.", -1, NULL,
    NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__csim(void)
{
    import_array();
    if (PyType_Ready(&StepperType) < 0)
        return NULL;
    PyObject *m = PyModule_Create(&module);
    if (m == NULL)
        return NULL;
    Py_INCREF(&StepperType);
    if (PyModule_AddObject(m, "Stepper", (PyObject *)&StepperType) < 0) {
        Py_DECREF(&StepperType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
