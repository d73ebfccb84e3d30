/* reflexd.daemon.loop._idlepoll: keep CPUs out of their idle state while the loop runs.
 *
 * When a CPU has nothing to run, the kernel's idle loop halts it (HLT). On a
 * virtual machine a halted vCPU is handed back to the host, which runs other
 * work on the physical core; the loop's next wake-up then pays the host's
 * rescheduling and finds its caches cold, so every stage of that tick runs
 * slower. On bare metal with a cpuidle driver the remedy is the PM QoS request
 * /dev/cpu_dma_latency = 0 (the daemon's Python side holds it); where there is
 * no cpuidle driver (the default HLT idle of most VMs) that request changes
 * nothing, and this module does the same job from user space: one thread per
 * CPU, pinned to it, under SCHED_IDLE, spinning on the CPU's pause hint.
 *
 * A SCHED_IDLE thread runs only when nothing else on its CPU wants to: any
 * other thread (SCHED_OTHER included) preempts it at its next wake-up, so the
 * pollers take only time that would have been idle. They never take the GIL,
 * block every signal (Python's handlers stay on the main thread) and run on
 * 64 KiB stacks (with mlockall(MCL_FUTURE) in effect a default 8 MiB stack
 * would be locked whole).
 *
 * start(cpus): start one poller per CPU index in the sequence (one set at a
 * time: RuntimeError if pollers run already; OSError naming the step that
 * failed, with every thread already started stopped again).
 * stop(): stop and join them; returns how many there were (0 when none).
 * cpus(): the CPUs of the running pollers, a tuple.
 */
#define _GNU_SOURCE
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <errno.h>
#include <pthread.h>
#include <sched.h>
#include <signal.h>
#include <stdatomic.h>
#include <string.h>

#define MAX_POLLERS 256
#define POLLER_STACK (64 * 1024)

static pthread_t pollers[MAX_POLLERS];
static int poller_cpu[MAX_POLLERS];
static int n_pollers = 0;
static atomic_int stop_flag;

static inline void cpu_relax(void) {
#if defined(__x86_64__) || defined(__i386__)
    __builtin_ia32_pause();
#elif defined(__aarch64__)
    __asm__ __volatile__("yield" ::: "memory");
#else
    __asm__ __volatile__("" ::: "memory");
#endif
}

/* each poller's start-up outcome: 0 while starting, 1 running, -errno refused */
static atomic_int poller_state[MAX_POLLERS];

static void *poll_main(void *arg) {
    atomic_int *state = arg;
    struct sched_param param;
    memset(&param, 0, sizeof param);
    if (sched_setscheduler(0, SCHED_IDLE, &param) != 0) {
        atomic_store(state, -errno);
        return NULL;
    }
    atomic_store(state, 1);
    while (!atomic_load_explicit(&stop_flag, memory_order_relaxed))
        cpu_relax();
    return NULL;
}

static void join_all(void) {
    atomic_store(&stop_flag, 1);
    for (int i = 0; i < n_pollers; i++)
        pthread_join(pollers[i], NULL);
    n_pollers = 0;
}

/* one poller on `cpu`: the affinity is set on the attributes, so the thread never
 * runs anywhere else; it puts itself under SCHED_IDLE before it polls (glibc's
 * attributes take only SCHED_OTHER, FIFO and RR), and the start waits for that */
static int start_one(int cpu, const char **step) {
    pthread_attr_t attr;
    int err = pthread_attr_init(&attr);
    if (err) { *step = "pthread_attr_init"; return err; }
    cpu_set_t set;
    CPU_ZERO(&set);
    CPU_SET(cpu, &set);
    atomic_int *state = &poller_state[n_pollers];
    atomic_store(state, 0);
    if ((err = pthread_attr_setstacksize(&attr, POLLER_STACK))) *step = "pthread_attr_setstacksize";
    else if ((err = pthread_attr_setaffinity_np(&attr, sizeof set, &set))) *step = "pthread_attr_setaffinity_np";
    else if ((err = pthread_create(&pollers[n_pollers], &attr, poll_main, state))) *step = "pthread_create";
    pthread_attr_destroy(&attr);
    if (err) return err;
    poller_cpu[n_pollers] = cpu;
    n_pollers++;
    int s;
    while ((s = atomic_load(state)) == 0)
        sched_yield();
    if (s < 0) {
        *step = "sched_setscheduler(SCHED_IDLE)";
        return -s;
    }
    return 0;
}

static PyObject *idle_start(PyObject *self, PyObject *arg) {
    (void)self;
    if (n_pollers) {
        PyErr_SetString(PyExc_RuntimeError, "idle pollers are running already: stop() them first");
        return NULL;
    }
    PyObject *seq = PySequence_Fast(arg, "start() takes a sequence of CPU indices");
    if (!seq) return NULL;
    Py_ssize_t n = PySequence_Fast_GET_SIZE(seq);
    if (n > MAX_POLLERS) {
        Py_DECREF(seq);
        return PyErr_Format(PyExc_ValueError, "at most %d CPUs, got %zd", MAX_POLLERS, n);
    }
    int cpus[MAX_POLLERS];
    for (Py_ssize_t i = 0; i < n; i++) {
        long c = PyLong_AsLong(PySequence_Fast_GET_ITEM(seq, i));
        if (c == -1 && PyErr_Occurred()) { Py_DECREF(seq); return NULL; }
        if (c < 0 || c >= CPU_SETSIZE) {
            Py_DECREF(seq);
            return PyErr_Format(PyExc_ValueError, "CPU index %ld outside 0..%d", c, CPU_SETSIZE - 1);
        }
        cpus[i] = (int)c;
    }
    Py_DECREF(seq);
    atomic_store(&stop_flag, 0);
    /* the pollers start with every signal blocked (a new thread inherits the mask) */
    sigset_t all, old;
    sigfillset(&all);
    pthread_sigmask(SIG_SETMASK, &all, &old);
    int err = 0;
    const char *step = "";
    int failed_cpu = -1;
    for (Py_ssize_t i = 0; i < n && !err; i++) {
        err = start_one(cpus[i], &step);
        if (err) failed_cpu = cpus[i];
    }
    pthread_sigmask(SIG_SETMASK, &old, NULL);
    if (err) {
        join_all();
        errno = err;
        return PyErr_Format(PyExc_OSError, "%s for the poller on CPU %d: %s", step, failed_cpu, strerror(err));
    }
    Py_RETURN_NONE;
}

static PyObject *idle_stop(PyObject *self, PyObject *noargs) {
    (void)self; (void)noargs;
    int n = n_pollers;
    Py_BEGIN_ALLOW_THREADS
    join_all();
    Py_END_ALLOW_THREADS
    return PyLong_FromLong(n);
}

static PyObject *idle_cpus(PyObject *self, PyObject *noargs) {
    (void)self; (void)noargs;
    PyObject *t = PyTuple_New(n_pollers);
    if (!t) return NULL;
    for (int i = 0; i < n_pollers; i++) {
        PyObject *c = PyLong_FromLong(poller_cpu[i]);
        if (!c) { Py_DECREF(t); return NULL; }
        PyTuple_SET_ITEM(t, i, c);
    }
    return t;
}

static PyMethodDef methods[] = {
    {"start", idle_start, METH_O, "start(cpus): one SCHED_IDLE poller pinned to each CPU index."},
    {"stop", idle_stop, METH_NOARGS, "stop() -> int: stop and join the pollers; how many there were."},
    {"cpus", idle_cpus, METH_NOARGS, "cpus() -> tuple: the CPUs of the running pollers."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef moddef = {
    PyModuleDef_HEAD_INIT, "_idlepoll",
    "SCHED_IDLE pollers that keep CPUs out of their idle state (see idlepoll.c).", -1, methods,
    NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__idlepoll(void) { return PyModule_Create(&moddef); }
