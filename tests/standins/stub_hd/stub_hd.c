/*
 * A stand-in for OpenHaptics' libHD.so, for reflexd's tests.
 *
 * It implements the subset of the HD API that reflexd binds, with C linkage
 * and the same types: handles, enums and error codes are unsigned int,
 * hdGetError() returns a struct by value, scheduler handles are unsigned
 * long. It is written from the API's published signatures alone.
 *
 * The "device" is a simple 3-joint arm integrated in the scheduler thread
 * over the real time since the previous tick (semi-implicit Euler steps of
 * at most one period; HD_INSTANTANEOUS_UPDATE_RATE is 1 / that time), per
 * joint:
 *     I q'' = tau - b q' - G(q),   G = (0, A cos q2, B sin q3)
 * with hard stops at the joint limits (position clamped, velocity zeroed).
 * Joint 3 is the absolute lower-arm angle, as the Touch reports it. Position
 * (mm) and velocity (mm/s) come from the Touch's forward kinematics (as in
 * reflexd.drivers.touch.kinematics).
 *
 * Scheduler: hdStartScheduler starts one thread that wakes on absolute
 * deadlines (clock_nanosleep, CLOCK_MONOTONIC); when it wakes late it skips
 * the missed deadlines, as a servo loop that keeps its phase. While paused
 * (stubhd_pause_servo) nothing moves and no callback runs. Each tick it calls every scheduled callback,
 * highest priority first, and removes those that return HD_CALLBACK_DONE.
 * hdScheduleSynchronous queues the callback for the scheduler thread and
 * blocks until it has returned DONE; when the scheduler is not running (or
 * when called from the scheduler thread) it calls the callback right away
 * in the calling thread, until it returns DONE. hdUnschedule does not wait:
 * a callback whose tick is in progress may run once more.
 *
 * Frames, as the library has them (OpenHaptics 3.x, HD/hd.h and
 * HD/hdDefines.h): hdBeginFrame latches the state and zeroes the frame's
 * torque; hdSetDoublev(HD_CURRENT_JOINT_TORQUE) sets it (mN m); hdEndFrame
 * applies it (when HD_FORCE_OUTPUT is enabled). Frames nest: a begin inside
 * the open frame only deepens it and the outermost end applies. ONE frame per
 * servo tick (the library's HD_ONE_FRAME_LIMIT, on by default): in the
 * scheduler thread, an hdBeginFrame after this tick's frame has ended is
 * refused with HD_ILLEGAL_BEGIN, and the calls of the refused frame then give
 * HD_FRAME_ERROR (torque set outside a frame) and HD_ILLEGAL_END. Outside the
 * scheduler thread every frame counts as its own tick. A joint torque is
 * applied as given: HD_MAX_FORCE_CLAMPING clamps Cartesian forces only, and
 * the library forwards joint torques unclamped (5000 mN m included) without
 * HD_EXCEEDED_MAX_FORCE. Both capabilities start disabled at init. State
 * queries outside a frame return the live state.
 *
 * Errors go on a stack (32 deep); hdGetError pops the MOST RECENT first, as
 * the header says, and returns {HD_SUCCESS, 0, 0} when it is empty. An
 * unknown device name makes hdInitDevice fail with HD_COMM_CONFIG_ERROR;
 * hdUnschedule of a handle that is not scheduled (a finished callback) gives
 * HD_INVALID_OPERATION. Error names and values are the header's.
 *
 * Test hooks: errors injected at the next hdEndFrame (several, pushed in
 * order) or at the next read inside a frame; a history of the applied torque
 * (every change, with the frame's begin and end times on CLOCK_MONOTONIC and
 * the frame number), so a test checks in C time when a torque reached the
 * motors; stubhd_busy_wait_ms, which spins in the calling thread (called
 * through ctypes.PyDLL it holds the GIL: a stalled interpreter).
 *
 * Test control functions start with stubhd_. Every entry point takes one
 * mutex; callbacks are called without it held.
 *
 * Build: gcc -shared -fPIC -O2 -pthread -Wall -Wextra -o libHD.so stub_hd.c -lm
 */
#define _GNU_SOURCE
#include <errno.h>
#include <math.h>
#include <pthread.h>
#include <stddef.h>
#include <string.h>
#include <time.h>

#define EXPORT __attribute__((visibility("default")))

typedef unsigned int HHD;
typedef unsigned int HDenum;
typedef unsigned int HDCallbackCode;
typedef unsigned long HDSchedulerHandle;
typedef HDCallbackCode (*HDSchedulerCallback)(void *);

typedef struct {
    unsigned int errorCode;
    int internalErrorCode;
    unsigned int hHD;
} HDErrorInfo;

#define HD_SUCCESS 0x0000u
#define HD_INVALID_ENUM 0x0100u
#define HD_INVALID_VALUE 0x0101u
#define HD_INVALID_OPERATION 0x0102u
#define HD_BAD_HANDLE 0x0104u
#define HD_DEVICE_ALREADY_INITIATED 0x0301u
#define HD_COMM_CONFIG_ERROR 0x0303u
#define HD_TIMER_ERROR 0x0304u
#define HD_ILLEGAL_BEGIN 0x0400u
#define HD_ILLEGAL_END 0x0401u
#define HD_FRAME_ERROR 0x0402u
#define HD_SCHEDULER_FULL 0x0501u

#define HD_INVALID_HANDLE 0xFFFFFFFFu
#define HD_CALLBACK_DONE 0u

#define HD_CURRENT_BUTTONS 0x2000u
#define HD_CURRENT_POSITION 0x2050u
#define HD_CURRENT_VELOCITY 0x2051u
#define HD_CURRENT_TRANSFORM 0x2052u
#define HD_CURRENT_JOINT_ANGLES 0x2100u
#define HD_CURRENT_GIMBAL_ANGLES 0x2150u
#define HD_DEVICE_MODEL_TYPE 0x2501u
#define HD_DEVICE_SERIAL_NUMBER 0x2504u
#define HD_CALIBRATION_STYLE 0x2555u
#define HD_UPDATE_RATE 0x2600u
#define HD_INSTANTANEOUS_UPDATE_RATE 0x2601u
#define HD_NOMINAL_MAX_FORCE 0x2603u
#define HD_NOMINAL_MAX_CONTINUOUS_FORCE 0x2604u
#define HD_CURRENT_FORCE 0x2700u
#define HD_CURRENT_JOINT_TORQUE 0x2703u
#define HD_LAST_JOINT_TORQUE 0x2802u
#define HD_FORCE_OUTPUT 0x4000u
#define HD_MAX_FORCE_CLAMPING 0x4001u
#define HD_CALIBRATION_OK 0x5000u
#define HD_CALIBRATION_NEEDS_UPDATE 0x5001u

#define STUB_STYLE_ENCODER_RESET 0x1
#define STUB_STYLE_AUTO 0x2
#define STUB_STYLE_INKWELL 0x4

#define MAX_ERRORS 32
#define MAX_CALLBACKS 32
#define MAX_PENDING 8
#define HISTORY 1024
#define STUB_DEVICE_NAME "Stub Touch"

static const double L1_MM = 134.0, L2_MM = 132.5;
static const double Q_MIN[3] = {-0.98, 0.0, -0.81};
static const double Q_MAX[3] = {0.98, 1.75, 3.0};
static const double REF_FORCE_N = 3.3;

/* One change of the applied torque. */
struct change {
    unsigned long long frame, tick;     /* the frame (hdEndFrame count) and servo tick that applied it */
    long long begin_ns, end_ns;         /* that frame's begin and end, CLOCK_MONOTONIC */
    long long prev_begin_ns, prev_end_ns; /* the frame before it (0: none) */
    double tau[3];                      /* the torque applied from then on, mN m */
};

struct entry {
    HDSchedulerHandle id;
    HDSchedulerCallback fn;
    void *user;
    unsigned short prio;
    int active, sync;
};

static struct {
    pthread_mutex_t mu;
    pthread_cond_t cv;
    /* device */
    int initialised, force_output, clamping, depth, buttons;
    HHD handle, next_handle;
    unsigned int fail_init_code;
    int fail_init_internal;
    /* errors pushed at the next hdEndFrame, in order; one pushed at the next read in a frame */
    unsigned int pending_code[MAX_PENDING];
    int pending_internal[MAX_PENDING], npending;
    unsigned int read_error;
    int read_internal;
    unsigned long long injected_frame; /* the frame in which the last injected error was pushed */
    /* frames */
    int framed_this_tick;              /* the scheduler thread has ended a frame in this tick */
    unsigned long long frames;
    long long frame_begin_ns, last_begin_ns, last_end_ns;
    struct change history[HISTORY];
    unsigned long long nchanges;
    long long busy_start_ns, busy_end_ns;
    double q[3], qd[3], gimbal[3];
    double fq[3], fqd[3], fg[3];
    int fbuttons;
    double tau_frame[3], tau_applied[3];
    HDErrorInfo errors[MAX_ERRORS];
    int nerrors;
    unsigned int calibration;
    int styles, last_style;
    double max_force_n, max_cont_force_n;
    double inertia[3], damping[3], grav_a, grav_b;
    /* scheduler */
    int running, paused;
    pthread_t thread;
    unsigned long rate_hz;
    unsigned long long ticks;
    double inst_rate_hz;
    struct entry cbs[MAX_CALLBACKS];
    HDSchedulerHandle next_id;
} g = {.mu = PTHREAD_MUTEX_INITIALIZER, .cv = PTHREAD_COND_INITIALIZER};

/* -- internals (called with g.mu held) ----------------------------------- */

static void push_error(unsigned int code, int internal)
{
    if (g.nerrors < MAX_ERRORS) {
        HDErrorInfo e = {code, internal, g.initialised ? g.handle : 0u};
        g.errors[g.nerrors++] = e;
    }
}

static int bad_handle(HHD h)
{
    if (!g.initialised || h != g.handle) {
        push_error(HD_BAD_HANDLE, 0);
        return 1;
    }
    return 0;
}

static void set_defaults(void)
{
    static const double q0[3] = {0.0, 0.3, 0.4};
    static const double g0[3] = {0.1, -0.2, 0.3};
    int j;
    g.initialised = g.force_output = g.clamping = g.depth = 0;
    g.buttons = 0;
    g.handle = 0;
    g.fail_init_code = 0;
    g.fail_init_internal = 0;
    g.npending = 0;
    g.read_error = 0;
    g.read_internal = 0;
    g.injected_frame = 0;
    g.framed_this_tick = 0;
    g.frames = 0;
    g.frame_begin_ns = g.last_begin_ns = g.last_end_ns = 0;
    g.nchanges = 0;
    g.busy_start_ns = g.busy_end_ns = 0;
    for (j = 0; j < 3; j++) {
        g.q[j] = q0[j];
        g.qd[j] = 0.0;
        g.gimbal[j] = g0[j];
        g.tau_frame[j] = g.tau_applied[j] = 0.0;
        g.inertia[j] = 3e-4;
        g.damping[j] = 2e-3;
    }
    g.grav_a = 0.02;
    g.grav_b = 0.01;
    g.nerrors = 0;
    g.calibration = HD_CALIBRATION_OK;
    g.styles = STUB_STYLE_INKWELL;
    g.last_style = 0;
    g.max_force_n = REF_FORCE_N;
    g.max_cont_force_n = 0.88;
    g.paused = 0;
    g.rate_hz = 1000;
    g.ticks = 0;
    g.inst_rate_hz = 0.0;
    memset(g.cbs, 0, sizeof g.cbs);
}

__attribute__((constructor)) static void stub_load(void)
{
    pthread_mutex_lock(&g.mu);
    set_defaults();
    pthread_mutex_unlock(&g.mu);
}

static void latch(void)
{
    memcpy(g.fq, g.q, sizeof g.fq);
    memcpy(g.fqd, g.qd, sizeof g.fqd);
    memcpy(g.fg, g.gimbal, sizeof g.fg);
    g.fbuttons = g.buttons;
}

/* A read inside a frame pushes the injected read error (once). */
static void read_hook(void)
{
    if (g.depth > 0 && g.read_error) {
        push_error(g.read_error, g.read_internal);
        g.read_error = 0;
        g.injected_frame = g.frames + 1; /* the frame in progress */
    }
}

static void fk_mm(const double *q, const double *qd, double *pos, double *vel)
{
    double s1 = sin(q[0]), c1 = cos(q[0]), s2 = sin(q[1]), c2 = cos(q[1]);
    double s3 = sin(q[2]), c3 = cos(q[2]);
    double r = L1_MM * c2 + L2_MM * s3;
    double rd = -L1_MM * s2 * qd[1] + L2_MM * c3 * qd[2];
    pos[0] = -r * s1;
    pos[1] = L1_MM * s2 - L2_MM * c3 + L2_MM;
    pos[2] = r * c1 - L1_MM;
    vel[0] = -rd * s1 - r * c1 * qd[0];
    vel[1] = L1_MM * c2 * qd[1] + L2_MM * s3 * qd[2];
    vel[2] = rd * c1 - r * s1 * qd[0];
}

static long long mono_ns(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (long long)t.tv_sec * 1000000000LL + t.tv_nsec;
}

/* Set the applied torque, recording it in the history when it changes. */
static void apply_torque(const double tau[3], long long begin_ns, long long end_ns)
{
    if (memcmp(tau, g.tau_applied, sizeof g.tau_applied) != 0) {
        struct change *c = &g.history[g.nchanges % HISTORY];
        c->frame = g.frames;
        c->tick = g.ticks;
        c->begin_ns = begin_ns;
        c->end_ns = end_ns;
        c->prev_begin_ns = g.last_begin_ns;
        c->prev_end_ns = g.last_end_ns;
        memcpy(c->tau, tau, sizeof c->tau);
        g.nchanges++;
        memcpy(g.tau_applied, tau, sizeof g.tau_applied);
    }
}

static void step_physics(double dt)
{
    double grav[3];
    int j;
    grav[0] = 0.0;
    grav[1] = g.grav_a * cos(g.q[1]);
    grav[2] = g.grav_b * sin(g.q[2]);
    for (j = 0; j < 3; j++) {
        double tau = g.force_output ? g.tau_applied[j] * 1e-3 : 0.0;
        g.qd[j] += dt * (tau - g.damping[j] * g.qd[j] - grav[j]) / g.inertia[j];
        g.q[j] += dt * g.qd[j];
        if (g.q[j] < Q_MIN[j]) {
            g.q[j] = Q_MIN[j];
            if (g.qd[j] < 0.0)
                g.qd[j] = 0.0;
        } else if (g.q[j] > Q_MAX[j]) {
            g.q[j] = Q_MAX[j];
            if (g.qd[j] > 0.0)
                g.qd[j] = 0.0;
        }
    }
}

static struct entry *find_entry(HDSchedulerHandle id)
{
    int i;
    for (i = 0; i < MAX_CALLBACKS; i++)
        if (g.cbs[i].active && g.cbs[i].id == id)
            return &g.cbs[i];
    return NULL;
}

static int in_scheduler_thread(void)
{
    return g.running && pthread_equal(pthread_self(), g.thread);
}

static long long ts_ns(const struct timespec *t)
{
    return (long long)t->tv_sec * 1000000000LL + t->tv_nsec;
}

/* -- scheduler thread ----------------------------------------------------- */

static void *scheduler_main(void *arg)
{
    struct timespec next, now;
    long long last_ns = 0;
    (void)arg;
    clock_gettime(CLOCK_MONOTONIC, &next);
    pthread_mutex_lock(&g.mu);
    while (g.running) {
        long long period = 1000000000LL / (long long)g.rate_hz, late, t, elapsed;
        struct entry snap[MAX_CALLBACKS];
        int n = 0, i, k, steps;
        pthread_mutex_unlock(&g.mu);
        t = ts_ns(&next) + period;
        next.tv_sec = (time_t)(t / 1000000000LL);
        next.tv_nsec = (long)(t % 1000000000LL);
        while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &next, NULL) == EINTR) {
        }
        clock_gettime(CLOCK_MONOTONIC, &now);
        /* Woken late: skip the missed deadlines, keep the phase. */
        late = ts_ns(&now) - ts_ns(&next);
        if (late >= period) {
            t = ts_ns(&next) + (late / period) * period;
            next.tv_sec = (time_t)(t / 1000000000LL);
            next.tv_nsec = (long)(t % 1000000000LL);
        }
        pthread_mutex_lock(&g.mu);
        if (!g.running)
            break;
        if (g.paused) {
            last_ns = 0; /* a stalled device: no motion, no rate */
            continue;
        }
        /* The arm moves in real time: integrate over the time since the last
         * tick (in steps of at most one period), which is also the
         * instantaneous update rate reported. */
        elapsed = last_ns ? ts_ns(&now) - last_ns : period;
        if (elapsed > 1000 * period)
            elapsed = 1000 * period;
        steps = (int)((elapsed + period - 1) / period);
        for (k = 0; k < steps; k++)
            step_physics((double)elapsed * 1e-9 / steps);
        g.inst_rate_hz = last_ns ? 1e9 / (double)(ts_ns(&now) - last_ns) : 0.0;
        last_ns = ts_ns(&now);
        g.ticks++;
        g.framed_this_tick = 0;
        for (i = 0; i < MAX_CALLBACKS; i++)
            if (g.cbs[i].active)
                snap[n++] = g.cbs[i];
        /* Highest priority first (insertion sort; n is small). */
        for (i = 1; i < n; i++) {
            struct entry e = snap[i];
            int j = i - 1;
            while (j >= 0 && snap[j].prio < e.prio) {
                snap[j + 1] = snap[j];
                j--;
            }
            snap[j + 1] = e;
        }
        for (i = 0; i < n; i++) {
            struct entry *live = find_entry(snap[i].id);
            HDCallbackCode code;
            if (live == NULL)
                continue;
            pthread_mutex_unlock(&g.mu);
            code = snap[i].fn(snap[i].user);
            pthread_mutex_lock(&g.mu);
            live = find_entry(snap[i].id);
            if (live != NULL && code == HD_CALLBACK_DONE) {
                live->active = 0;
                pthread_cond_broadcast(&g.cv);
            }
        }
    }
    /* Synchronous calls still queued will never run: drop them (their callers return). */
    for (int i = 0; i < MAX_CALLBACKS; i++)
        if (g.cbs[i].sync)
            g.cbs[i].active = 0;
    pthread_cond_broadcast(&g.cv);
    pthread_mutex_unlock(&g.mu);
    return NULL;
}

/* -- device ------------------------------------------------------------- */

EXPORT HHD hdInitDevice(const char *name)
{
    HHD h = HD_INVALID_HANDLE;
    pthread_mutex_lock(&g.mu);
    if (g.fail_init_code) {
        push_error(g.fail_init_code, g.fail_init_internal);
    } else if (name != NULL && strcmp(name, "Default Device") != 0 && strcmp(name, STUB_DEVICE_NAME) != 0) {
        push_error(HD_COMM_CONFIG_ERROR, -1);
    } else if (g.initialised) {
        push_error(HD_DEVICE_ALREADY_INITIATED, 0);
    } else {
        static const double zero[3] = {0.0, 0.0, 0.0};
        g.initialised = 1;
        g.handle = h = ++g.next_handle;
        g.force_output = g.clamping = g.depth = 0;
        apply_torque(zero, 0, 0);
    }
    pthread_mutex_unlock(&g.mu);
    return h;
}

EXPORT void hdDisableDevice(HHD h)
{
    pthread_mutex_lock(&g.mu);
    if (!bad_handle(h)) {
        static const double zero[3] = {0.0, 0.0, 0.0};
        g.initialised = g.force_output = g.depth = 0;
        apply_torque(zero, 0, 0);
    }
    pthread_mutex_unlock(&g.mu);
}

EXPORT void hdMakeCurrentDevice(HHD h)
{
    pthread_mutex_lock(&g.mu);
    (void)bad_handle(h);
    pthread_mutex_unlock(&g.mu);
}

EXPORT HHD hdGetCurrentDevice(void)
{
    HHD h;
    pthread_mutex_lock(&g.mu);
    h = g.initialised ? g.handle : HD_INVALID_HANDLE;
    pthread_mutex_unlock(&g.mu);
    return h;
}

EXPORT void hdBeginFrame(HHD h)
{
    pthread_mutex_lock(&g.mu);
    if (!bad_handle(h)) {
        if (g.depth > 0) {
            g.depth++; /* nested: the outermost end applies */
        } else if (in_scheduler_thread() && g.framed_this_tick) {
            push_error(HD_ILLEGAL_BEGIN, 0); /* one frame per servo tick */
        } else {
            g.depth = 1;
            g.frame_begin_ns = mono_ns();
            latch();
            memset(g.tau_frame, 0, sizeof g.tau_frame);
        }
    }
    pthread_mutex_unlock(&g.mu);
}

EXPORT void hdEndFrame(HHD h)
{
    static const double zero[3] = {0.0, 0.0, 0.0};
    long long end_ns;
    int i;
    pthread_mutex_lock(&g.mu);
    if (bad_handle(h)) {
        pthread_mutex_unlock(&g.mu);
        return;
    }
    if (g.depth == 0) {
        push_error(HD_ILLEGAL_END, 0);
        pthread_mutex_unlock(&g.mu);
        return;
    }
    if (--g.depth > 0) {
        pthread_mutex_unlock(&g.mu);
        return;
    }
    g.frames++;
    if (in_scheduler_thread())
        g.framed_this_tick = 1;
    end_ns = mono_ns();
    apply_torque(g.force_output ? g.tau_frame : zero, g.frame_begin_ns, end_ns);
    g.last_begin_ns = g.frame_begin_ns;
    g.last_end_ns = end_ns;
    for (i = 0; i < g.npending; i++)
        push_error(g.pending_code[i], g.pending_internal[i]);
    if (g.npending)
        g.injected_frame = g.frames;
    g.npending = 0;
    pthread_mutex_unlock(&g.mu);
}

EXPORT HDErrorInfo hdGetError(void)
{
    HDErrorInfo e = {HD_SUCCESS, 0, 0u};
    pthread_mutex_lock(&g.mu);
    if (g.nerrors > 0)
        e = g.errors[--g.nerrors]; /* the most recent first */
    pthread_mutex_unlock(&g.mu);
    return e;
}

EXPORT const char *hdGetErrorString(unsigned int code)
{
    switch (code) {
    case 0x0000: return "no error";
    case 0x0100: return "unknown parameter or capability";
    case 0x0101: return "value out of range";
    case 0x0102: return "operation not allowed now";
    case 0x0103: return "wrong input type";
    case 0x0104: return "no device with this handle";
    case 0x0200: return "motors too warm, forces disabled";
    case 0x0201: return "commanded force above the device maximum";
    case 0x0202: return "force impulse above the device maximum";
    case 0x0203: return "velocity above the device maximum";
    case 0x0204: return "force output failed";
    case 0x0300: return "the device reported a fault";
    case 0x0301: return "device already initialised";
    case 0x0302: return "lost communication with the device";
    case 0x0303: return "device configuration not found";
    case 0x0304: return "servo timer failed";
    case 0x0400: return "frame already begun";
    case 0x0401: return "no frame to end";
    case 0x0402: return "frame error";
    case 0x0500: return "invalid scheduler priority";
    case 0x0501: return "too many scheduled callbacks";
    case 0x0600: return "no valid license";
    default: return "unknown error";
    }
}

EXPORT void hdEnable(HDenum cap)
{
    pthread_mutex_lock(&g.mu);
    if (cap == HD_FORCE_OUTPUT)
        g.force_output = 1;
    else if (cap == HD_MAX_FORCE_CLAMPING)
        g.clamping = 1;
    else
        push_error(HD_INVALID_ENUM, 0);
    pthread_mutex_unlock(&g.mu);
}

EXPORT void hdDisable(HDenum cap)
{
    pthread_mutex_lock(&g.mu);
    if (cap == HD_FORCE_OUTPUT) {
        static const double zero[3] = {0.0, 0.0, 0.0};
        long long t = mono_ns();
        g.force_output = 0;
        apply_torque(zero, t, t);
    } else if (cap == HD_MAX_FORCE_CLAMPING) {
        g.clamping = 0;
    } else {
        push_error(HD_INVALID_ENUM, 0);
    }
    pthread_mutex_unlock(&g.mu);
}

EXPORT void hdGetDoublev(HDenum p, double *out)
{
    const double *q, *qd, *gim;
    double pos[3], vel[3];
    int j;
    pthread_mutex_lock(&g.mu);
    if (out == NULL) {
        push_error(HD_INVALID_VALUE, 0);
        pthread_mutex_unlock(&g.mu);
        return;
    }
    read_hook();
    q = g.depth ? g.fq : g.q;
    qd = g.depth ? g.fqd : g.qd;
    gim = g.depth ? g.fg : g.gimbal;
    fk_mm(q, qd, pos, vel);
    switch (p) {
    case HD_CURRENT_POSITION: memcpy(out, pos, sizeof pos); break;
    case HD_CURRENT_VELOCITY: memcpy(out, vel, sizeof vel); break;
    case HD_CURRENT_TRANSFORM:
        for (j = 0; j < 16; j++)
            out[j] = (j % 5 == 0) ? 1.0 : 0.0;
        memcpy(out + 12, pos, sizeof pos);
        break;
    case HD_CURRENT_JOINT_ANGLES: memcpy(out, q, 3 * sizeof(double)); break;
    case HD_CURRENT_GIMBAL_ANGLES: memcpy(out, gim, 3 * sizeof(double)); break;
    case HD_NOMINAL_MAX_FORCE: out[0] = g.max_force_n; break;
    case HD_NOMINAL_MAX_CONTINUOUS_FORCE: out[0] = g.max_cont_force_n; break;
    case HD_UPDATE_RATE: out[0] = (double)g.rate_hz; break;
    case HD_INSTANTANEOUS_UPDATE_RATE: out[0] = g.inst_rate_hz; break;
    case HD_CURRENT_FORCE: memset(out, 0, 3 * sizeof(double)); break;
    case HD_CURRENT_JOINT_TORQUE: memcpy(out, g.tau_frame, sizeof g.tau_frame); break;
    case HD_LAST_JOINT_TORQUE: memcpy(out, g.tau_applied, sizeof g.tau_applied); break;
    default: push_error(HD_INVALID_ENUM, 0); break;
    }
    pthread_mutex_unlock(&g.mu);
}

static int get_int_param(HDenum p, long *v)
{
    switch (p) {
    case HD_CURRENT_BUTTONS: *v = g.depth ? g.fbuttons : g.buttons; return 1;
    case HD_CALIBRATION_STYLE: *v = g.styles; return 1;
    case HD_UPDATE_RATE: *v = (long)g.rate_hz; return 1;
    case HD_INSTANTANEOUS_UPDATE_RATE: *v = (long)lround(g.inst_rate_hz); return 1;
    default: push_error(HD_INVALID_ENUM, 0); return 0;
    }
}

/* Under the lock: HD_INVALID_VALUE for a NULL out, else get_int_param. Returns 1
 * with *v set when the caller is to store *v into out, 0 when an error was pushed. */
static int read_int_param(HDenum p, const void *out, long *v)
{
    int ok = 0;
    pthread_mutex_lock(&g.mu);
    read_hook();
    if (out == NULL)
        push_error(HD_INVALID_VALUE, 0);
    else
        ok = get_int_param(p, v);
    pthread_mutex_unlock(&g.mu);
    return ok;
}

EXPORT void hdGetIntegerv(HDenum p, int *out)
{
    long v;
    if (read_int_param(p, out, &v))
        *out = (int)v;
}

EXPORT void hdGetLongv(HDenum p, long *out)
{
    long v;
    if (read_int_param(p, out, &v))
        *out = v;
}

EXPORT void hdSetDoublev(HDenum p, const double *in)
{
    pthread_mutex_lock(&g.mu);
    if (in == NULL)
        push_error(HD_INVALID_VALUE, 0);
    else if (p != HD_CURRENT_JOINT_TORQUE)
        push_error(HD_INVALID_ENUM, 0);
    else if (g.depth == 0)
        push_error(HD_FRAME_ERROR, 0);
    else
        memcpy(g.tau_frame, in, sizeof g.tau_frame);
    pthread_mutex_unlock(&g.mu);
}

EXPORT void hdSetLongv(HDenum p, const long *in)
{
    (void)p;
    pthread_mutex_lock(&g.mu);
    push_error(in == NULL ? HD_INVALID_VALUE : HD_INVALID_ENUM, 0);
    pthread_mutex_unlock(&g.mu);
}

EXPORT const char *hdGetString(HDenum p)
{
    const char *s = NULL;
    pthread_mutex_lock(&g.mu);
    if (p == HD_DEVICE_MODEL_TYPE)
        s = STUB_DEVICE_NAME;
    else if (p == HD_DEVICE_SERIAL_NUMBER)
        s = "STUB-0001";
    else
        push_error(HD_INVALID_ENUM, 0);
    pthread_mutex_unlock(&g.mu);
    return s;
}

EXPORT unsigned int hdCheckCalibration(void)
{
    unsigned int s;
    pthread_mutex_lock(&g.mu);
    s = g.calibration;
    pthread_mutex_unlock(&g.mu);
    return s;
}

EXPORT void hdUpdateCalibration(HDenum style)
{
    pthread_mutex_lock(&g.mu);
    if (style == 0 || (style & (style - 1)) != 0 || !(style & (unsigned int)g.styles)) {
        push_error(HD_INVALID_VALUE, 0);
    } else {
        g.last_style = (int)style;
        if (g.calibration == HD_CALIBRATION_NEEDS_UPDATE)
            g.calibration = HD_CALIBRATION_OK;
    }
    pthread_mutex_unlock(&g.mu);
}

/* -- scheduler ------------------------------------------------------------ */

EXPORT void hdStartScheduler(void)
{
    pthread_mutex_lock(&g.mu);
    if (!g.running) {
        int rc;
        g.running = 1;
        rc = pthread_create(&g.thread, NULL, scheduler_main, NULL);
        if (rc != 0) {
            g.running = 0;
            push_error(HD_TIMER_ERROR, rc);
        }
    }
    pthread_mutex_unlock(&g.mu);
}

EXPORT void hdStopScheduler(void)
{
    pthread_t t;
    pthread_mutex_lock(&g.mu);
    if (!g.running) {
        pthread_mutex_unlock(&g.mu);
        return;
    }
    if (in_scheduler_thread()) {
        push_error(HD_INVALID_OPERATION, 0);
        pthread_mutex_unlock(&g.mu);
        return;
    }
    g.running = 0;
    t = g.thread;
    pthread_cond_broadcast(&g.cv);
    pthread_mutex_unlock(&g.mu);
    pthread_join(t, NULL);
}

EXPORT void hdSetSchedulerRate(unsigned long rate_hz)
{
    pthread_mutex_lock(&g.mu);
    if (rate_hz < 100 || rate_hz > 10000)
        push_error(HD_INVALID_VALUE, 0);
    else
        g.rate_hz = rate_hz;
    pthread_mutex_unlock(&g.mu);
}

static HDSchedulerHandle add_entry(HDSchedulerCallback cb, void *user, unsigned short prio, int sync)
{
    int i;
    for (i = 0; i < MAX_CALLBACKS; i++) {
        if (!g.cbs[i].active) {
            struct entry e = {++g.next_id, cb, user, prio, 1, sync};
            g.cbs[i] = e;
            return e.id;
        }
    }
    push_error(HD_SCHEDULER_FULL, 0);
    return HD_INVALID_HANDLE;
}

EXPORT HDSchedulerHandle hdScheduleAsynchronous(HDSchedulerCallback cb, void *user, unsigned short prio)
{
    HDSchedulerHandle id = HD_INVALID_HANDLE;
    pthread_mutex_lock(&g.mu);
    if (cb == NULL)
        push_error(HD_INVALID_VALUE, 0);
    else
        id = add_entry(cb, user, prio, 0);
    pthread_mutex_unlock(&g.mu);
    return id;
}

EXPORT void hdScheduleSynchronous(HDSchedulerCallback cb, void *user, unsigned short prio)
{
    HDSchedulerHandle id;
    pthread_mutex_lock(&g.mu);
    if (cb == NULL) {
        push_error(HD_INVALID_VALUE, 0);
        pthread_mutex_unlock(&g.mu);
        return;
    }
    if (!g.running || in_scheduler_thread()) {
        pthread_mutex_unlock(&g.mu);
        while (cb(user) != HD_CALLBACK_DONE) {
        }
        return;
    }
    id = add_entry(cb, user, prio, 1);
    while (id != HD_INVALID_HANDLE && g.running && find_entry(id) != NULL)
        pthread_cond_wait(&g.cv, &g.mu);
    if (id != HD_INVALID_HANDLE && find_entry(id) != NULL)
        find_entry(id)->active = 0; /* the scheduler stopped before it ran */
    pthread_mutex_unlock(&g.mu);
}

EXPORT void hdUnschedule(HDSchedulerHandle id)
{
    struct entry *e;
    pthread_mutex_lock(&g.mu);
    e = find_entry(id);
    if (e == NULL) {
        push_error(HD_INVALID_OPERATION, 0); /* not scheduled: finished, or never was */
    } else {
        e->active = 0;
        pthread_cond_broadcast(&g.cv);
    }
    pthread_mutex_unlock(&g.mu);
}

EXPORT unsigned char hdWaitForCompletion(HDSchedulerHandle id, unsigned int wait_code)
{
    unsigned char scheduled;
    pthread_mutex_lock(&g.mu);
    if (wait_code == 1u && !in_scheduler_thread())
        while (g.running && find_entry(id) != NULL)
            pthread_cond_wait(&g.cv, &g.mu);
    scheduled = find_entry(id) != NULL;
    pthread_mutex_unlock(&g.mu);
    return scheduled;
}

/* -- test control ----------------------------------------------------------- */

/* Stop the scheduler and restore every default (no device initialised). */
EXPORT void stubhd_reset(void)
{
    hdStopScheduler();
    pthread_mutex_lock(&g.mu);
    set_defaults();
    pthread_mutex_unlock(&g.mu);
}

/* The next hdEndFrame pushes this error (once); called again before that frame,
 * the errors are pushed in the order given (up to 8). */
EXPORT void stubhd_inject_error(unsigned int code, int internal)
{
    pthread_mutex_lock(&g.mu);
    if (g.npending < MAX_PENDING) {
        g.pending_code[g.npending] = code;
        g.pending_internal[g.npending] = internal;
        g.npending++;
    }
    pthread_mutex_unlock(&g.mu);
}

/* The next state read inside a frame (hdGetDoublev, hdGetIntegerv) pushes this error (once). */
EXPORT void stubhd_inject_read_error(unsigned int code, int internal)
{
    pthread_mutex_lock(&g.mu);
    g.read_error = code;
    g.read_internal = internal;
    pthread_mutex_unlock(&g.mu);
}

/* The frame number (1-based count of ended frames) in which the last injected error was pushed (0: none). */
EXPORT unsigned long long stubhd_injected_frame(void)
{
    unsigned long long f;
    pthread_mutex_lock(&g.mu);
    f = g.injected_frame;
    pthread_mutex_unlock(&g.mu);
    return f;
}

/* Frames ended so far. */
EXPORT unsigned long long stubhd_frames(void)
{
    unsigned long long f;
    pthread_mutex_lock(&g.mu);
    f = g.frames;
    pthread_mutex_unlock(&g.mu);
    return f;
}

/* The last changes of the applied torque, oldest first (up to n, at most 1024 kept);
 * returns how many were copied. */
EXPORT int stubhd_torque_history(struct change *out, int n)
{
    unsigned long long first, i;
    int k = 0;
    pthread_mutex_lock(&g.mu);
    first = g.nchanges > HISTORY ? g.nchanges - HISTORY : 0;
    if (g.nchanges - first > (unsigned long long)n)
        first = g.nchanges - (unsigned long long)n;
    for (i = first; i < g.nchanges; i++)
        out[k++] = g.history[i % HISTORY];
    pthread_mutex_unlock(&g.mu);
    return k;
}

/* Spin for ms milliseconds in the calling thread without the stub's lock (the
 * servo thread goes on); records the span. Through ctypes.PyDLL the caller
 * holds the GIL all along. */
EXPORT void stubhd_busy_wait_ms(int ms)
{
    long long start = mono_ns(), end = start + (long long)ms * 1000000LL, t;
    do {
        t = mono_ns();
    } while (t < end);
    pthread_mutex_lock(&g.mu);
    g.busy_start_ns = start;
    g.busy_end_ns = t;
    pthread_mutex_unlock(&g.mu);
}

/* The span of the last stubhd_busy_wait_ms, CLOCK_MONOTONIC ns. */
EXPORT void stubhd_busy_span(long long *start_ns, long long *end_ns)
{
    pthread_mutex_lock(&g.mu);
    *start_ns = g.busy_start_ns;
    *end_ns = g.busy_end_ns;
    pthread_mutex_unlock(&g.mu);
}

/* Every hdInitDevice fails with this error until called with code 0. */
EXPORT void stubhd_fail_init(unsigned int code, int internal)
{
    pthread_mutex_lock(&g.mu);
    g.fail_init_code = code;
    g.fail_init_internal = internal;
    pthread_mutex_unlock(&g.mu);
}

EXPORT void stubhd_set_buttons(int buttons)
{
    pthread_mutex_lock(&g.mu);
    g.buttons = buttons;
    pthread_mutex_unlock(&g.mu);
}

EXPORT void stubhd_set_gimbal(const double rad[3])
{
    pthread_mutex_lock(&g.mu);
    memcpy(g.gimbal, rad, sizeof g.gimbal);
    pthread_mutex_unlock(&g.mu);
}

EXPORT void stubhd_set_state(const double q_rad[3], const double qd_rad_s[3])
{
    pthread_mutex_lock(&g.mu);
    memcpy(g.q, q_rad, sizeof g.q);
    memcpy(g.qd, qd_rad_s, sizeof g.qd);
    pthread_mutex_unlock(&g.mu);
}

EXPORT void stubhd_get_state(double q_rad[3], double qd_rad_s[3])
{
    pthread_mutex_lock(&g.mu);
    memcpy(q_rad, g.q, sizeof g.q);
    memcpy(qd_rad_s, g.qd, sizeof g.qd);
    pthread_mutex_unlock(&g.mu);
}

/* Per-joint inertia (kg m^2), viscous damping (N m s/rad), gravity A and B (N m). */
EXPORT void stubhd_set_dynamics(const double inertia[3], const double damping[3], double a, double b)
{
    pthread_mutex_lock(&g.mu);
    memcpy(g.inertia, inertia, sizeof g.inertia);
    memcpy(g.damping, damping, sizeof g.damping);
    g.grav_a = a;
    g.grav_b = b;
    pthread_mutex_unlock(&g.mu);
}

/* The joint torque the last frame applied, mN m. */
EXPORT void stubhd_get_applied_torque(double out_mnm[3])
{
    pthread_mutex_lock(&g.mu);
    memcpy(out_mnm, g.tau_applied, sizeof g.tau_applied);
    pthread_mutex_unlock(&g.mu);
}

/* Paused: the scheduler stops calling callbacks and the physics stops (a stalled device). */
EXPORT void stubhd_pause_servo(int paused)
{
    pthread_mutex_lock(&g.mu);
    g.paused = paused;
    pthread_mutex_unlock(&g.mu);
}

EXPORT void stubhd_set_calibration(unsigned int status)
{
    pthread_mutex_lock(&g.mu);
    g.calibration = status;
    pthread_mutex_unlock(&g.mu);
}

EXPORT void stubhd_set_calibration_styles(int styles)
{
    pthread_mutex_lock(&g.mu);
    g.styles = styles;
    pthread_mutex_unlock(&g.mu);
}

/* The style of the last successful hdUpdateCalibration (0: none). */
EXPORT int stubhd_last_calibration_style(void)
{
    int s;
    pthread_mutex_lock(&g.mu);
    s = g.last_style;
    pthread_mutex_unlock(&g.mu);
    return s;
}

EXPORT void stubhd_set_max_force(double nominal_n, double continuous_n)
{
    pthread_mutex_lock(&g.mu);
    g.max_force_n = nominal_n;
    g.max_cont_force_n = continuous_n;
    pthread_mutex_unlock(&g.mu);
}

/* Servo ticks run (not counting paused ones). */
EXPORT unsigned long long stubhd_ticks(void)
{
    unsigned long long t;
    pthread_mutex_lock(&g.mu);
    t = g.ticks;
    pthread_mutex_unlock(&g.mu);
    return t;
}

/* Number of scheduled callbacks; their priorities go to prios (up to n). */
EXPORT int stubhd_callbacks(unsigned short *prios, int n)
{
    int i, k = 0;
    pthread_mutex_lock(&g.mu);
    for (i = 0; i < MAX_CALLBACKS; i++) {
        if (g.cbs[i].active) {
            if (prios != NULL && k < n)
                prios[k] = g.cbs[i].prio;
            k++;
        }
    }
    pthread_mutex_unlock(&g.mu);
    return k;
}

/* Bit 0 device initialised, bit 1 scheduler running, bit 2 force output, bit 3 clamping. */
EXPORT int stubhd_status(void)
{
    int s;
    pthread_mutex_lock(&g.mu);
    s = (g.initialised ? 1 : 0) | (g.running ? 2 : 0) | (g.force_output ? 4 : 0) | (g.clamping ? 8 : 0);
    pthread_mutex_unlock(&g.mu);
    return s;
}
