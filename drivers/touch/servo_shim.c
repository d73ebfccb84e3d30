/*
 * The Touch's servo tick in C: reflexd.drivers.touch._servo.
 *
 * The HD scheduler calls rxservo_tick(ctx) once per servo tick in its own
 * thread. The callback never touches Python (no GIL): a stalled interpreter
 * cannot keep it from running, so an unrenewed command still expires. The
 * module's PyInit is trivial; Python loads this same file with
 * ctypes.CDLL(module.__file__) to reach the functions below (ctypes releases
 * the GIL during each call). It does not link libHD: Python passes the libHD
 * function pointers it uses to rxservo_setup, so it drives the vendor library
 * and the test stub alike.
 *
 * One tick, in ONE frame (the library allows one frame per servo tick,
 * HD_ONE_FRAME_LIMIT, enabled by default; a second hdBeginFrame after the
 * tick's frame has ended is refused with HD_ILLEGAL_BEGIN):
 *   hdBeginFrame; read joint angles, gimbal angles, buttons, the instantaneous
 *   update rate; stamp CLOCK_MONOTONIC; pop the errors the reads raised;
 *   choose the torque; hdSetDoublev(HD_CURRENT_JOINT_TORQUE); hdEndFrame; pop
 *   the errors of the set and the end; publish the state.
 * The torque is the latest command when
 *   - its stamp is no older than the command timeout (else zero, counted in
 *     expired_ticks: a recorded, non-fatal condition; the command applies
 *     again as soon as a fresh one is written),
 *   - no fault is latched, no stop was asked, and it was written after the
 *     last fault (a command from before a fault is never re-applied),
 * and zero otherwise.
 *
 * Errors. hdGetError returns the MOST RECENT error first (HD/hdDevice.h,
 * included by HD/hd.h, OpenHaptics 3.x); every error of the tick is popped
 * (at most RX_MAX_POP each time) and the worst acts: a fatal one
 * (HD_DEVICE_FAULT, HD_COMM_ERROR, HD_COMM_CONFIG_ERROR, HD_TIMER_ERROR)
 * over a force error (0x02xx) over any other; between equals the oldest, the
 * likely cause. Any error latches a fault (the first one until Python takes
 * it; later ones are counted), zero torque reaches the motors, and only then
 * is the fault handed to Python (whoever sees a fault sees zero applied):
 *   - an error raised by a read is seen before the torque is set, so this
 *     tick's own open frame carries zero;
 *   - an error raised by hdSetDoublev or hdEndFrame comes after the torque
 *     was sent; the next tick's frame carries zero (a second frame in this
 *     tick would be refused). After a fatal one the servo thread also calls
 *     hdDisable(HD_FORCE_OUTPUT) at once, because the device may no longer
 *     take frames, and the callback returns DONE only after that zero tick.
 *   A fatal error from a read returns DONE at once (zero was in the frame).
 * While a fault waits for Python the torque stays zero, and a command
 * written before the fault was handed over is never applied.
 * A stop (rxservo_stop) sends one zero frame and returns DONE.
 *
 * Threads. Command and state cross threads through seqlocks: the command's
 * writers (any thread, serialised among themselves by a compare-and-swap on
 * the sequence) never block the callback, which makes at most
 * RX_CMD_ATTEMPTS attempts to read a consistent command and applies zero
 * otherwise (counted in torn_commands). The callback is the state's only
 * writer. The fault is handed over by a flag: 0 the servo thread may write
 * it, 1 it is latched for Python (read, then released by rxservo_take_fault).
 * rxservo_wait blocks a reader until the next tick with a futex the callback
 * wakes without waiting on anything. Every shared word is accessed with
 * __atomic builtins.
 *
 * Units: joint angles rad, torque mN m (HD's), times CLOCK_MONOTONIC ns.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <limits.h>
#include <linux/futex.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <sys/syscall.h>
#include <time.h>
#include <unistd.h>

#define RX_EXPORT __attribute__((visibility("default")))

/* -- the HD API's types and the values used (HD/hdDefines.h, OpenHaptics 3.x) -- */
typedef unsigned int HHD;
typedef unsigned int HDenum;
typedef struct {
    unsigned int errorCode;
    int internalErrorCode;
    unsigned int hHD;
} HDErrorInfo;

typedef void (*rx_frame_fn)(HHD);
typedef void (*rx_getd_fn)(HDenum, double *);
typedef void (*rx_geti_fn)(HDenum, int *);
typedef void (*rx_setd_fn)(HDenum, const double *);
typedef HDErrorInfo (*rx_geterr_fn)(void);
typedef void (*rx_cap_fn)(HDenum);

#define RX_HD_SUCCESS 0x0000u
#define RX_HD_DEVICE_FAULT 0x0300u
#define RX_HD_COMM_ERROR 0x0302u
#define RX_HD_COMM_CONFIG_ERROR 0x0303u
#define RX_HD_TIMER_ERROR 0x0304u
#define RX_HD_CURRENT_BUTTONS 0x2000u
#define RX_HD_CURRENT_JOINT_ANGLES 0x2100u
#define RX_HD_CURRENT_GIMBAL_ANGLES 0x2150u
#define RX_HD_INSTANTANEOUS_UPDATE_RATE 0x2601u
#define RX_HD_CURRENT_JOINT_TORQUE 0x2703u
#define RX_HD_FORCE_OUTPUT 0x4000u
#define RX_CALLBACK_DONE 0u
#define RX_CALLBACK_CONTINUE 1u

/* Fault kinds (rxservo_take_fault). */
#define RX_FAULT_HD 1       /* an HD error: code is the HD code */
#define RX_FAULT_INTERNAL 2 /* the shim itself: code is one of RX_INTERNAL_* */
#define RX_INTERNAL_NOT_SET_UP 1

#define RX_MAX_POP 32
#define RX_CMD_ATTEMPTS 4
#define RX_READ_ATTEMPTS 100000
/* A gap of more than this many periods restarts the velocity filter. */
#define RX_VELOCITY_RESET_TICKS 20.0

/* The state published every tick (mirrored by the Python binding: keep in step). */
typedef struct {
    int64_t stamp_ns;
    double q[3];
    double qd[3];
    double gimbal[3];
    double tau_mnm[3]; /* the torque set in this tick's frame */
    double rate_hz;    /* HD_INSTANTANEOUS_UPDATE_RATE as read */
    int32_t buttons;
    int32_t expired;   /* the command had expired at this tick */
    uint64_t tick;     /* ticks run so far, this one included */
} rx_state;

/* Counters, read by Python (mirrored by the binding). */
typedef struct {
    uint64_t ticks;
    uint64_t expired_ticks;  /* ticks with an expired command (zero applied) */
    uint64_t expiries;       /* fresh -> expired transitions */
    uint64_t torn_commands;  /* ticks the command could not be read consistently (zero applied) */
    uint64_t errors;         /* HD errors popped in servo ticks */
    uint64_t dropped_faults; /* faults latched while an earlier one waited for Python */
    int64_t command_stamp_ns; /* stamp of the latest command (0: none yet) */
    int64_t timeout_ns;
} rx_counters;

typedef struct {
    /* set-up: written by rxservo_setup before scheduling, read-only afterwards */
    int set_up;
    HHD handle;
    rx_frame_fn begin, end;
    rx_getd_fn getd;
    rx_geti_fn geti;
    rx_setd_fn setd;
    rx_geterr_fn geterr;
    rx_cap_fn disable;
    int64_t timeout_ns;
    double period_s, filter_hz;

    /* command: seqlock, any writer (64 bits: the sequence is also compared, never wraps) */
    uint64_t cmd_seq;
    double cmd[3];
    int64_t cmd_stamp_ns;

    /* state: seqlock, the servo thread writes */
    uint32_t st_seq;
    rx_state st;

    /* flags */
    int stop;       /* Python asks for a zero frame and DONE */
    int done;       /* the callback has returned DONE */
    int fault_flag; /* 0: the servo thread owns the fault fields; 1: latched for Python */
    uint32_t tick_seq; /* futex word: bumped after every tick and at DONE */
    int waiters;

    /* fault fields (ownership by fault_flag) */
    int fault_kind, fault_fatal, fault_internal;
    unsigned int fault_code;

    /* servo-thread-only */
    uint64_t min_cmd_seq;  /* commands with a sequence <= this predate the last fault */
    int hold_zero;         /* a fault happened: zero until Python has taken it */
    int local_kind, local_fatal, local_internal; /* a fault not yet published (0: none) */
    unsigned int local_code;
    int zero_then_done;    /* a fatal error from hdEndFrame: zero this tick, then DONE */
    int was_expired;
    int have_prev;
    int64_t prev_stamp_ns;
    double prev_q[3], vel[3];

    rx_counters c;
} rx_servo;

/* -- atomics ------------------------------------------------------------------ */
static inline void st_dbl(double *p, double v) { __atomic_store(p, &v, __ATOMIC_RELAXED); }
static inline double ld_dbl(const double *p)
{
    double v;
    __atomic_load(p, &v, __ATOMIC_RELAXED);
    return v;
}
#define ST(p, v) __atomic_store_n((p), (v), __ATOMIC_RELAXED)
#define LD(p) __atomic_load_n((p), __ATOMIC_RELAXED)

static int64_t now_ns(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (int64_t)t.tv_sec * 1000000000LL + t.tv_nsec;
}

static void wake_waiters(rx_servo *s)
{
    __atomic_add_fetch(&s->tick_seq, 1u, __ATOMIC_SEQ_CST);
    if (__atomic_load_n(&s->waiters, __ATOMIC_SEQ_CST) > 0)
        syscall(SYS_futex, &s->tick_seq, FUTEX_WAKE_PRIVATE, INT_MAX, NULL, NULL, 0);
}

/* -- errors --------------------------------------------------------------------- */
static int is_fatal(unsigned int code)
{
    return code == RX_HD_DEVICE_FAULT || code == RX_HD_COMM_ERROR || code == RX_HD_COMM_CONFIG_ERROR
           || code == RX_HD_TIMER_ERROR;
}

static int severity(unsigned int code)
{
    if (is_fatal(code))
        return 3;
    if (code >= 0x0200u && code <= 0x02FFu)
        return 2;
    return 1;
}

/* Pop every pending error (most recent first, at most RX_MAX_POP); the worst
 * goes to *worst (an older one of equal severity wins: the likely cause).
 * Returns how many were popped. */
static int pop_errors(rx_servo *s, HDErrorInfo *worst)
{
    int n = 0;
    worst->errorCode = RX_HD_SUCCESS;
    worst->internalErrorCode = 0;
    worst->hHD = 0;
    while (n < RX_MAX_POP) {
        HDErrorInfo e = s->geterr();
        if (e.errorCode == RX_HD_SUCCESS)
            break;
        n++;
        if (worst->errorCode == RX_HD_SUCCESS || severity(e.errorCode) >= severity(worst->errorCode))
            *worst = e;
    }
    if (n)
        ST(&s->c.errors, LD(&s->c.errors) + (uint64_t)n);
    return n;
}

/* A fault in this tick: zero from now on, published by publish_fault once the
 * zero has reached the motors (so whoever sees the fault sees zero applied).
 * The first one of a tick is kept; later ones are counted. */
static void latch_fault(rx_servo *s, int kind, unsigned int code, int internal, int fatal)
{
    s->hold_zero = 1;
    if (s->local_kind != 0) {
        ST(&s->c.dropped_faults, LD(&s->c.dropped_faults) + 1);
        return;
    }
    s->local_kind = kind;
    s->local_code = code;
    s->local_internal = internal;
    s->local_fatal = fatal;
}

/* Hand the tick's fault to Python; a command written before this is never applied. */
static void publish_fault(rx_servo *s)
{
    if (s->local_kind == 0)
        return;
    /* Even: the next write ends at +2; odd: the write in progress ends at +1
     * and began before the fault, so it is refused too. */
    s->min_cmd_seq = __atomic_load_n(&s->cmd_seq, __ATOMIC_ACQUIRE) + 1u;
    if (__atomic_load_n(&s->fault_flag, __ATOMIC_ACQUIRE) != 0) {
        ST(&s->c.dropped_faults, LD(&s->c.dropped_faults) + 1); /* the previous one is still unread */
    } else {
        s->fault_kind = s->local_kind;
        s->fault_code = s->local_code;
        s->fault_internal = s->local_internal;
        s->fault_fatal = s->local_fatal;
        __atomic_store_n(&s->fault_flag, 1, __ATOMIC_RELEASE);
    }
    s->local_kind = 0;
}

/* -- the command -------------------------------------------------------------------- */
/* The command to apply at t, or zero (returns 0 for zero). */
static int command_now(rx_servo *s, int64_t t, double out[3], int *expired)
{
    int attempt;
    *expired = 0;
    out[0] = out[1] = out[2] = 0.0;
    if (s->hold_zero || __atomic_load_n(&s->stop, __ATOMIC_ACQUIRE)
        || __atomic_load_n(&s->fault_flag, __ATOMIC_ACQUIRE))
        return 0;
    for (attempt = 0; attempt < RX_CMD_ATTEMPTS; attempt++) {
        uint64_t a = __atomic_load_n(&s->cmd_seq, __ATOMIC_ACQUIRE), b;
        double c0, c1, c2;
        int64_t stamp;
        if (a & 1u)
            continue;
        c0 = ld_dbl(&s->cmd[0]);
        c1 = ld_dbl(&s->cmd[1]);
        c2 = ld_dbl(&s->cmd[2]);
        stamp = LD(&s->cmd_stamp_ns);
        __atomic_thread_fence(__ATOMIC_ACQUIRE);
        b = __atomic_load_n(&s->cmd_seq, __ATOMIC_RELAXED);
        if (a != b)
            continue;
        if (a <= s->min_cmd_seq)
            return 0; /* nothing written yet, or written before the last fault */
        if (t - stamp > s->timeout_ns) {
            *expired = 1;
            return 0;
        }
        out[0] = c0;
        out[1] = c1;
        out[2] = c2;
        return 1;
    }
    ST(&s->c.torn_commands, LD(&s->c.torn_commands) + 1);
    return 0;
}

/* -- the state ------------------------------------------------------------------------ */
static void update_velocity(rx_servo *s, int64_t stamp, const double q[3], double rate_hz)
{
    int j;
    if (!s->have_prev) {
        s->vel[0] = s->vel[1] = s->vel[2] = 0.0;
    } else {
        double period = s->period_s;
        double dt = rate_hz > 0.0 ? 1.0 / rate_hz : 0.0; /* NaN and 0 fail the test below */
        double a;
        if (!(0.25 * period <= dt && dt < INFINITY)) {
            double ticks = nearbyint((double)(stamp - s->prev_stamp_ns) * 1e-9 / period);
            dt = (ticks < 1.0 ? 1.0 : ticks) * period;
        }
        a = (s->filter_hz <= 0.0 || dt > RX_VELOCITY_RESET_TICKS * period)
                ? 1.0
                : 1.0 - exp(-2.0 * M_PI * s->filter_hz * dt);
        for (j = 0; j < 3; j++) {
            double raw = (q[j] - s->prev_q[j]) / dt;
            s->vel[j] = s->vel[j] + a * (raw - s->vel[j]);
        }
    }
    s->have_prev = 1;
    s->prev_stamp_ns = stamp;
    memcpy(s->prev_q, q, sizeof s->prev_q);
}

static void publish(rx_servo *s, int64_t stamp, const double q[3], const double g[3], int buttons,
                    double rate_hz, const double tau[3], int expired, uint64_t tick)
{
    uint32_t seq = LD(&s->st_seq);
    int j;
    ST(&s->st_seq, seq + 1u);
    __atomic_thread_fence(__ATOMIC_RELEASE);
    ST(&s->st.stamp_ns, stamp);
    for (j = 0; j < 3; j++) {
        st_dbl(&s->st.q[j], q[j]);
        st_dbl(&s->st.qd[j], s->vel[j]);
        st_dbl(&s->st.gimbal[j], g[j]);
        st_dbl(&s->st.tau_mnm[j], tau[j]);
    }
    st_dbl(&s->st.rate_hz, rate_hz);
    ST(&s->st.buttons, (int32_t)buttons);
    ST(&s->st.expired, (int32_t)expired);
    ST(&s->st.tick, tick);
    __atomic_store_n(&s->st_seq, seq + 2u, __ATOMIC_RELEASE);
}

static unsigned int finish(rx_servo *s)
{
    publish_fault(s);
    __atomic_store_n(&s->done, 1, __ATOMIC_RELEASE);
    wake_waiters(s);
    return RX_CALLBACK_DONE;
}

static void zero_frame(rx_servo *s)
{
    static const double zero[3] = {0.0, 0.0, 0.0};
    HDErrorInfo ignored;
    s->begin(s->handle);
    s->setd(RX_HD_CURRENT_JOINT_TORQUE, zero);
    s->end(s->handle);
    (void)pop_errors(s, &ignored);
}

/* -- the callback ------------------------------------------------------------------------ */
RX_EXPORT unsigned int rxservo_tick(void *user)
{
    rx_servo *s = (rx_servo *)user;
    double q[3] = {0, 0, 0}, g[3] = {0, 0, 0}, tau[3] = {0, 0, 0}, rate = 0.0;
    int buttons = 0, expired = 0;
    int64_t stamp;
    uint64_t tick;
    HDErrorInfo read_err, end_err;

    if (s == NULL)
        return RX_CALLBACK_DONE;
    if (!__atomic_load_n(&s->set_up, __ATOMIC_ACQUIRE)) {
        latch_fault(s, RX_FAULT_INTERNAL, RX_INTERNAL_NOT_SET_UP, 0, 1);
        return finish(s);
    }
    tick = LD(&s->c.ticks) + 1;
    ST(&s->c.ticks, tick);
    if (s->hold_zero && s->local_kind == 0 && !__atomic_load_n(&s->fault_flag, __ATOMIC_ACQUIRE))
        s->hold_zero = 0; /* Python took the fault: fresh commands apply again */
    if (s->zero_then_done || __atomic_load_n(&s->stop, __ATOMIC_ACQUIRE)) {
        zero_frame(s);
        return finish(s);
    }
    s->begin(s->handle);
    s->getd(RX_HD_CURRENT_JOINT_ANGLES, q);
    s->getd(RX_HD_CURRENT_GIMBAL_ANGLES, g);
    s->geti(RX_HD_CURRENT_BUTTONS, &buttons);
    s->getd(RX_HD_INSTANTANEOUS_UPDATE_RATE, &rate);
    stamp = now_ns();
    pop_errors(s, &read_err);
    if (read_err.errorCode != RX_HD_SUCCESS)
        latch_fault(s, RX_FAULT_HD, read_err.errorCode, read_err.internalErrorCode,
                    is_fatal(read_err.errorCode));
    (void)command_now(s, stamp, tau, &expired); /* zero while a fault is latched */
    s->setd(RX_HD_CURRENT_JOINT_TORQUE, tau);
    s->end(s->handle);
    pop_errors(s, &end_err);
    /* A fault of this tick's reads or of the previous tick's hdEndFrame: this
     * frame carried zero, so Python may see it now. */
    publish_fault(s);
    if (expired) {
        ST(&s->c.expired_ticks, LD(&s->c.expired_ticks) + 1);
        if (!s->was_expired)
            ST(&s->c.expiries, LD(&s->c.expiries) + 1);
    }
    s->was_expired = expired;
    update_velocity(s, stamp, q, rate);
    publish(s, stamp, q, g, buttons, rate, tau, expired, tick);
    if (read_err.errorCode != RX_HD_SUCCESS && is_fatal(read_err.errorCode))
        return finish(s); /* this frame carried zero (and the fault is published) */
    if (end_err.errorCode != RX_HD_SUCCESS) {
        /* the torque was already sent: the next tick's frame carries zero, then the fault is seen */
        int fatal = is_fatal(end_err.errorCode);
        latch_fault(s, RX_FAULT_HD, end_err.errorCode, end_err.internalErrorCode, fatal);
        if (fatal) {
            s->disable(RX_HD_FORCE_OUTPUT);
            s->zero_then_done = 1;
        }
    }
    wake_waiters(s);
    return RX_CALLBACK_CONTINUE;
}

/* -- control (any thread) ---------------------------------------------------------------------- */
RX_EXPORT void *rxservo_new(void) { return calloc(1, sizeof(rx_servo)); }

RX_EXPORT void rxservo_free(void *p) { free(p); }

/* Address of rxservo_tick, for hdScheduleAsynchronous. */
RX_EXPORT void *rxservo_callback(void) { return (void *)&rxservo_tick; }

/* Prepare for a run (before the callback is scheduled; resets every field).
 * timeout_ns: command timeout (> 0); period_s: the servo period; filter_hz:
 * the velocity low-pass cut-off (<= 0: none). Returns 0, or -1 for a missing
 * function or a bad number. */
RX_EXPORT int rxservo_setup(void *p, unsigned int handle, void *begin, void *end, void *getd, void *geti,
                            void *setd, void *geterr, void *disable, int64_t timeout_ns, double period_s,
                            double filter_hz)
{
    rx_servo *s = (rx_servo *)p;
    if (s == NULL || !begin || !end || !getd || !geti || !setd || !geterr || !disable || timeout_ns <= 0
        || !(period_s > 0.0))
        return -1;
    memset(s, 0, sizeof *s);
    s->handle = handle;
    s->begin = (rx_frame_fn)begin;
    s->end = (rx_frame_fn)end;
    s->getd = (rx_getd_fn)getd;
    s->geti = (rx_geti_fn)geti;
    s->setd = (rx_setd_fn)setd;
    s->geterr = (rx_geterr_fn)geterr;
    s->disable = (rx_cap_fn)disable;
    s->timeout_ns = timeout_ns;
    s->c.timeout_ns = timeout_ns;
    s->period_s = period_s;
    s->filter_hz = filter_hz;
    __atomic_store_n(&s->set_up, 1, __ATOMIC_RELEASE);
    return 0;
}

/* Store a command (mN m) stamped now on CLOCK_MONOTONIC; zero is stored while
 * a fault waits for Python. Returns the stamp. */
RX_EXPORT int64_t rxservo_command(void *p, double t1, double t2, double t3)
{
    rx_servo *s = (rx_servo *)p;
    uint64_t seq;
    int64_t stamp;
    if (__atomic_load_n(&s->fault_flag, __ATOMIC_ACQUIRE))
        t1 = t2 = t3 = 0.0;
    for (;;) {
        seq = __atomic_load_n(&s->cmd_seq, __ATOMIC_RELAXED);
        if (!(seq & 1u)
            && __atomic_compare_exchange_n(&s->cmd_seq, &seq, seq + 1u, 0, __ATOMIC_ACQUIRE, __ATOMIC_RELAXED))
            break;
    }
    __atomic_thread_fence(__ATOMIC_RELEASE);
    stamp = now_ns();
    st_dbl(&s->cmd[0], t1);
    st_dbl(&s->cmd[1], t2);
    st_dbl(&s->cmd[2], t3);
    ST(&s->cmd_stamp_ns, stamp);
    ST(&s->c.command_stamp_ns, stamp);
    __atomic_store_n(&s->cmd_seq, seq + 2u, __ATOMIC_RELEASE);
    return stamp;
}

/* Ask the callback for a zero frame and DONE (close). */
RX_EXPORT void rxservo_stop(void *p)
{
    rx_servo *s = (rx_servo *)p;
    __atomic_store_n(&s->stop, 1, __ATOMIC_RELEASE);
    wake_waiters(s);
}

RX_EXPORT int rxservo_done(void *p) { return __atomic_load_n(&((rx_servo *)p)->done, __ATOMIC_ACQUIRE); }

RX_EXPORT uint32_t rxservo_tick_seq(void *p)
{
    return __atomic_load_n(&((rx_servo *)p)->tick_seq, __ATOMIC_SEQ_CST);
}

/* Block until the tick sequence differs from seq or timeout_ns has passed
 * (a spurious return is possible: the caller re-checks). */
RX_EXPORT void rxservo_wait(void *p, uint32_t seq, int64_t timeout_ns)
{
    rx_servo *s = (rx_servo *)p;
    struct timespec ts;
    if (timeout_ns <= 0)
        return;
    ts.tv_sec = (time_t)(timeout_ns / 1000000000LL);
    ts.tv_nsec = (long)(timeout_ns % 1000000000LL);
    __atomic_add_fetch(&s->waiters, 1, __ATOMIC_SEQ_CST);
    if (__atomic_load_n(&s->tick_seq, __ATOMIC_SEQ_CST) == seq)
        syscall(SYS_futex, &s->tick_seq, FUTEX_WAIT_PRIVATE, seq, &ts, NULL, 0);
    __atomic_sub_fetch(&s->waiters, 1, __ATOMIC_SEQ_CST);
}

/* Wake every rxservo_wait (close from another thread). */
RX_EXPORT void rxservo_wake(void *p) { wake_waiters((rx_servo *)p); }

/* Copy the latest state into out. Returns 1, or 0 when no consistent copy
 * could be made (the servo thread was preempted mid-publish: try again). */
RX_EXPORT int rxservo_read_state(void *p, rx_state *out)
{
    rx_servo *s = (rx_servo *)p;
    int attempt, j;
    for (attempt = 0; attempt < RX_READ_ATTEMPTS; attempt++) {
        uint32_t a = __atomic_load_n(&s->st_seq, __ATOMIC_ACQUIRE), b;
        if (a & 1u)
            continue;
        out->stamp_ns = LD(&s->st.stamp_ns);
        for (j = 0; j < 3; j++) {
            out->q[j] = ld_dbl(&s->st.q[j]);
            out->qd[j] = ld_dbl(&s->st.qd[j]);
            out->gimbal[j] = ld_dbl(&s->st.gimbal[j]);
            out->tau_mnm[j] = ld_dbl(&s->st.tau_mnm[j]);
        }
        out->rate_hz = ld_dbl(&s->st.rate_hz);
        out->buttons = LD(&s->st.buttons);
        out->expired = LD(&s->st.expired);
        out->tick = LD(&s->st.tick);
        __atomic_thread_fence(__ATOMIC_ACQUIRE);
        b = __atomic_load_n(&s->st_seq, __ATOMIC_RELAXED);
        if (a == b)
            return 1;
    }
    return 0;
}

/* Whether a fault is latched (without taking it). */
RX_EXPORT int rxservo_fault_pending(void *p)
{
    return __atomic_load_n(&((rx_servo *)p)->fault_flag, __ATOMIC_ACQUIRE);
}

/* Take the latched fault: returns its kind (0: none) with code, internal code
 * and fatal flag, and releases the slot for the next one. */
RX_EXPORT int rxservo_take_fault(void *p, unsigned int *code, int *internal, int *fatal)
{
    rx_servo *s = (rx_servo *)p;
    int kind;
    if (!__atomic_load_n(&s->fault_flag, __ATOMIC_ACQUIRE))
        return 0;
    kind = s->fault_kind;
    *code = s->fault_code;
    *internal = s->fault_internal;
    *fatal = s->fault_fatal;
    __atomic_store_n(&s->fault_flag, 0, __ATOMIC_RELEASE);
    return kind;
}

RX_EXPORT void rxservo_counters(void *p, rx_counters *out)
{
    rx_servo *s = (rx_servo *)p;
    out->ticks = LD(&s->c.ticks);
    out->expired_ticks = LD(&s->c.expired_ticks);
    out->expiries = LD(&s->c.expiries);
    out->torn_commands = LD(&s->c.torn_commands);
    out->errors = LD(&s->c.errors);
    out->dropped_faults = LD(&s->c.dropped_faults);
    out->command_stamp_ns = LD(&s->c.command_stamp_ns);
    out->timeout_ns = LD(&s->c.timeout_ns);
}

RX_EXPORT size_t rxservo_state_size(void) { return sizeof(rx_state); }
RX_EXPORT size_t rxservo_counters_size(void) { return sizeof(rx_counters); }

/* -- the Python module (no functions: ctypes reaches the ones above) ---------------------------- */
static struct PyModuleDef rx_module = {
    PyModuleDef_HEAD_INIT, "_servo",
    "The Touch's servo tick in C; reached through ctypes.CDLL(__file__) "
    "(reflexd.drivers.touch.servo).",
    -1, NULL, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__servo(void) { return PyModule_Create(&rx_module); }
