/*
 * fake_libhd.c -- a stand-in for the OpenHaptics HD API (libHD.so) used by the tests of
 * drivers/touch.py. It implements the subset of the HD API the driver calls, with the
 * types and constants of hdDefines.h, simulates a 3-DOF Touch (a point mass on a light
 * spring, moved by the rendered force; positions in mm as libHD reports them), runs a real
 * servo scheduler thread that calls the scheduled callbacks at the scheduler rate, and
 * RECORDS what it was asked (enabled capabilities, forces set, frames, init names) so the
 * tests can check the driver's behaviour. Extra functions prefixed fakehd_ control and
 * query the fake; they are not part of the HD API.
 *
 * Build: cc -shared -fPIC -O2 -pthread -o libHD.so fake_libhd.c -lm
 */
#include <math.h>
#include <pthread.h>
#include <stdint.h>
#include <string.h>
#include <time.h>

typedef unsigned int HDuint;
typedef unsigned char HDboolean;
typedef unsigned long HDulong;
typedef unsigned short HDushort;
typedef int HDint;
typedef double HDdouble;
typedef unsigned int HDerror;
typedef unsigned int HDenum;
typedef const char *HDstring;
typedef unsigned int HHD;
typedef unsigned int HDCallbackCode;
typedef unsigned long HDSchedulerHandle;
typedef HDCallbackCode (*HDSchedulerCallback)(void *pUserData);

typedef struct {
    HDerror errorCode;
    int internalErrorCode;
    HHD hHD;
} HDErrorInfo;

#define HD_SUCCESS 0x0000
#define HD_INVALID_ENUM 0x0100
#define HD_INVALID_VALUE 0x0101
#define HD_INVALID_OPERATION 0x0102
#define HD_BAD_HANDLE 0x0104
#define HD_EXCEEDED_MAX_FORCE 0x0201
#define HD_DEVICE_ALREADY_INITIATED 0x0301
#define HD_COMM_ERROR 0x0302
#define HD_COMM_CONFIG_ERROR 0x0303
#define HD_ILLEGAL_BEGIN 0x0400
#define HD_ILLEGAL_END 0x0401
#define HD_SCHEDULER_FULL 0x0501

#define HD_CURRENT_BUTTONS 0x2000
#define HD_CURRENT_POSITION 0x2050
#define HD_CURRENT_VELOCITY 0x2051
#define HD_DEVICE_MODEL_TYPE 0x2501
#define HD_DEVICE_SERIAL_NUMBER 0x2504
#define HD_USABLE_WORKSPACE_DIMENSIONS 0x2551
#define HD_INPUT_DOF 0x2553
#define HD_OUTPUT_DOF 0x2554
#define HD_UPDATE_RATE 0x2600
#define HD_NOMINAL_MAX_FORCE 0x2603
#define HD_NOMINAL_MAX_CONTINUOUS_FORCE 0x2604
#define HD_MOTOR_TEMPERATURE 0x2605
#define HD_CURRENT_FORCE 0x2700
#define HD_FORCE_OUTPUT 0x4000
#define HD_MAX_FORCE_CLAMPING 0x4001
#define HD_FORCE_RAMPING 0x4002
#define HD_SOFTWARE_FORCE_LIMIT 0x4003
#define HD_ONE_FRAME_LIMIT 0x4004
#define HD_INVALID_HANDLE 0xFFFFFFFFu
#define HD_CALLBACK_DONE 0
#define HD_CALLBACK_CONTINUE 1

#define MAX_ERRORS 16
#define MAX_CALLBACKS 8
#define N_CAPS 5
#define NAME_LEN 128

static pthread_mutex_t g_lock = PTHREAD_MUTEX_INITIALIZER;

static struct {
    /* device */
    int initialised;
    HHD handle;
    char init_name[NAME_LEN];
    int init_calls, init_failures_pending, disable_calls, make_current_calls;
    int enabled[N_CAPS];
    int enable_calls[N_CAPS];
    /* simulated stylus, SI units inside */
    double pos[3], vel[3], force[3];
    int buttons;
    double motor_temp;
    double max_force, max_cont_force;
    /* frames and forces */
    int in_frame;
    long frames, forces_set, forces_clamped, forces_outside_frame;
    double max_force_norm_seen;
    /* errors */
    HDErrorInfo errors[MAX_ERRORS];
    int n_errors;
    /* scheduler */
    unsigned long rate;
    int running, stall;
    pthread_t thread;
    HDSchedulerCallback callbacks[MAX_CALLBACKS];
    void *user_data[MAX_CALLBACKS];
    long callback_calls;
} g = {.max_force = 3.3, .max_cont_force = 0.88, .motor_temp = 0.2, .rate = 1000};

static void push_error(HDerror code, int internal) {
    if (g.n_errors < MAX_ERRORS) {
        g.errors[g.n_errors].errorCode = code;
        g.errors[g.n_errors].internalErrorCode = internal;
        g.errors[g.n_errors].hHD = g.handle;
        g.n_errors++;
    }
}

static int cap_index(HDenum cap) {
    if (cap < HD_FORCE_OUTPUT || cap > HD_ONE_FRAME_LIMIT) return -1;
    return (int)(cap - HD_FORCE_OUTPUT);
}

/* ------------------------------------------------------------------ HD API */
HHD hdInitDevice(HDstring pConfigName) {
    pthread_mutex_lock(&g_lock);
    HHD result = HD_INVALID_HANDLE;
    g.init_calls++;
    strncpy(g.init_name, pConfigName ? pConfigName : "<HD_DEFAULT_DEVICE>", NAME_LEN - 1);
    if (g.init_failures_pending > 0) {
        g.init_failures_pending--;
        push_error(HD_COMM_CONFIG_ERROR, -1);
    } else if (g.initialised) {
        push_error(HD_DEVICE_ALREADY_INITIATED, 0);
    } else {
        g.initialised = 1;
        g.handle = 1;
        g.in_frame = 0;
        memset(g.enabled, 0, sizeof g.enabled);
        memset(g.force, 0, sizeof g.force);
        result = g.handle;
    }
    pthread_mutex_unlock(&g_lock);
    return result;
}

HDErrorInfo hdGetError(void) {
    pthread_mutex_lock(&g_lock);
    HDErrorInfo info = {HD_SUCCESS, 0, g.handle};
    if (g.n_errors > 0) {
        info = g.errors[0];
        memmove(&g.errors[0], &g.errors[1], (size_t)(g.n_errors - 1) * sizeof(HDErrorInfo));
        g.n_errors--;
    }
    pthread_mutex_unlock(&g_lock);
    return info;
}

void hdMakeCurrentDevice(HHD hHD) {
    pthread_mutex_lock(&g_lock);
    g.make_current_calls++;
    if (!g.initialised || hHD != g.handle) push_error(HD_BAD_HANDLE, 0);
    pthread_mutex_unlock(&g_lock);
}

void hdDisableDevice(HHD hHD) {
    pthread_mutex_lock(&g_lock);
    g.disable_calls++;
    if (!g.initialised || hHD != g.handle) push_error(HD_BAD_HANDLE, 0);
    g.initialised = 0;
    memset(g.force, 0, sizeof g.force);
    pthread_mutex_unlock(&g_lock);
}

void hdEnable(HDenum cap) {
    pthread_mutex_lock(&g_lock);
    int i = cap_index(cap);
    if (i < 0 || !g.initialised) push_error(i < 0 ? HD_INVALID_ENUM : HD_INVALID_OPERATION, 0);
    else { g.enabled[i] = 1; g.enable_calls[i]++; }
    pthread_mutex_unlock(&g_lock);
}

void hdDisable(HDenum cap) {
    pthread_mutex_lock(&g_lock);
    int i = cap_index(cap);
    if (i < 0) push_error(HD_INVALID_ENUM, 0);
    else g.enabled[i] = 0;
    pthread_mutex_unlock(&g_lock);
}

HDboolean hdIsEnabled(HDenum cap) {
    pthread_mutex_lock(&g_lock);
    int i = cap_index(cap);
    HDboolean r = (HDboolean)(i >= 0 && g.enabled[i]);
    pthread_mutex_unlock(&g_lock);
    return r;
}

void hdGetDoublev(HDenum name, HDdouble *v) {
    pthread_mutex_lock(&g_lock);
    int i;
    switch (name) {
    case HD_CURRENT_POSITION: for (i = 0; i < 3; i++) v[i] = g.pos[i] * 1000.0; break;
    case HD_CURRENT_VELOCITY: for (i = 0; i < 3; i++) v[i] = g.vel[i] * 1000.0; break;
    case HD_CURRENT_FORCE: for (i = 0; i < 3; i++) v[i] = g.force[i]; break;
    case HD_NOMINAL_MAX_FORCE: v[0] = g.max_force; break;
    case HD_NOMINAL_MAX_CONTINUOUS_FORCE: v[0] = g.max_cont_force; break;
    case HD_MOTOR_TEMPERATURE: for (i = 0; i < 6; i++) v[i] = g.motor_temp; break;
    case HD_USABLE_WORKSPACE_DIMENSIONS: {
        const double w[6] = {-80.0, -60.0, -35.0, 80.0, 60.0, 35.0};
        memcpy(v, w, sizeof w);
        break;
    }
    default: push_error(HD_INVALID_ENUM, (int)name);
    }
    pthread_mutex_unlock(&g_lock);
}

void hdGetIntegerv(HDenum name, HDint *v) {
    pthread_mutex_lock(&g_lock);
    switch (name) {
    case HD_CURRENT_BUTTONS: v[0] = g.buttons; break;
    case HD_UPDATE_RATE: v[0] = (HDint)g.rate; break;
    case HD_INPUT_DOF: v[0] = 6; break;
    case HD_OUTPUT_DOF: v[0] = 3; break;
    default: push_error(HD_INVALID_ENUM, (int)name);
    }
    pthread_mutex_unlock(&g_lock);
}

HDstring hdGetString(HDenum name) {
    switch (name) {
    case HD_DEVICE_MODEL_TYPE: return "Touch (fake libHD)";
    case HD_DEVICE_SERIAL_NUMBER: return "FAKE-0001";
    default: return "";
    }
}

void hdSetDoublev(HDenum name, const HDdouble *v) {
    pthread_mutex_lock(&g_lock);
    if (name != HD_CURRENT_FORCE) {
        push_error(HD_INVALID_ENUM, (int)name);
    } else {
        double f[3] = {v[0], v[1], v[2]};
        double n = sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2]);
        g.forces_set++;
        if (!g.in_frame) g.forces_outside_frame++;
        if (n > g.max_force_norm_seen) g.max_force_norm_seen = n;
        if (n > g.max_force) {
            if (g.enabled[HD_MAX_FORCE_CLAMPING - HD_FORCE_OUTPUT]) {
                for (int i = 0; i < 3; i++) f[i] *= g.max_force / n;
                g.forces_clamped++;
            } else {
                push_error(HD_EXCEEDED_MAX_FORCE, 0);
                f[0] = f[1] = f[2] = 0.0;
            }
        }
        if (!g.enabled[HD_FORCE_OUTPUT - HD_FORCE_OUTPUT]) f[0] = f[1] = f[2] = 0.0;
        memcpy(g.force, f, sizeof f);
    }
    pthread_mutex_unlock(&g_lock);
}

void hdBeginFrame(HHD hHD) {
    pthread_mutex_lock(&g_lock);
    if (!g.initialised || hHD != g.handle) push_error(HD_BAD_HANDLE, 0);
    else if (g.in_frame) push_error(HD_ILLEGAL_BEGIN, 0);
    else g.in_frame = 1;
    pthread_mutex_unlock(&g_lock);
}

void hdEndFrame(HHD hHD) {
    pthread_mutex_lock(&g_lock);
    if (!g.in_frame || hHD != g.handle) {
        push_error(HD_ILLEGAL_END, 0);
    } else {
        /* one servo period of the simulated stylus: 0.1 kg on a 50 N/m spring, 1.5 N s/m */
        double dt = 1.0 / (double)g.rate;
        for (int i = 0; i < 3; i++) {
            double a = (g.force[i] - 50.0 * g.pos[i] - 1.5 * g.vel[i]) / 0.1;
            g.vel[i] += a * dt;
            g.pos[i] += g.vel[i] * dt;
        }
        g.in_frame = 0;
        g.frames++;
    }
    pthread_mutex_unlock(&g_lock);
}

void hdSetSchedulerRate(HDulong rate) {
    pthread_mutex_lock(&g_lock);
    if (rate < 100 || rate > 2000) push_error(HD_INVALID_VALUE, (int)rate);
    else g.rate = rate;
    pthread_mutex_unlock(&g_lock);
}

static void run_callbacks(void) {
    HDSchedulerCallback cbs[MAX_CALLBACKS];
    void *data[MAX_CALLBACKS];
    pthread_mutex_lock(&g_lock);
    memcpy(cbs, g.callbacks, sizeof cbs);
    memcpy(data, g.user_data, sizeof data);
    pthread_mutex_unlock(&g_lock);
    for (int i = 0; i < MAX_CALLBACKS; i++) {
        if (!cbs[i]) continue;
        HDCallbackCode code = cbs[i](data[i]); /* no lock held: the callback calls the API */
        pthread_mutex_lock(&g_lock);
        g.callback_calls++;
        if (code == HD_CALLBACK_DONE && g.callbacks[i] == cbs[i]) g.callbacks[i] = NULL;
        pthread_mutex_unlock(&g_lock);
    }
}

static void *scheduler_main(void *arg) {
    (void)arg;
    struct timespec next;
    clock_gettime(CLOCK_MONOTONIC, &next);
    for (;;) {
        pthread_mutex_lock(&g_lock);
        int running = g.running, stall = g.stall;
        long period_ns = (long)(1000000000L / (long)g.rate);
        pthread_mutex_unlock(&g_lock);
        if (!running) break;
        if (!stall) run_callbacks();
        next.tv_nsec += period_ns;
        while (next.tv_nsec >= 1000000000L) { next.tv_nsec -= 1000000000L; next.tv_sec++; }
        struct timespec now;
        clock_gettime(CLOCK_MONOTONIC, &now);
        if (now.tv_sec > next.tv_sec + 1) next = now; /* fell far behind: resynchronise */
        clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &next, NULL);
    }
    return NULL;
}

void hdStartScheduler(void) {
    pthread_mutex_lock(&g_lock);
    int start = !g.running;
    if (start) g.running = 1;
    pthread_mutex_unlock(&g_lock);
    if (start) pthread_create(&g.thread, NULL, scheduler_main, NULL);
}

void hdStopScheduler(void) {
    pthread_mutex_lock(&g_lock);
    int was = g.running;
    g.running = 0;
    pthread_mutex_unlock(&g_lock);
    if (was) pthread_join(g.thread, NULL);
}

HDSchedulerHandle hdScheduleAsynchronous(HDSchedulerCallback cb, void *data, HDushort prio) {
    (void)prio;
    pthread_mutex_lock(&g_lock);
    HDSchedulerHandle h = HD_INVALID_HANDLE;
    for (int i = 0; i < MAX_CALLBACKS; i++) {
        if (!g.callbacks[i]) { g.callbacks[i] = cb; g.user_data[i] = data; h = (HDSchedulerHandle)i; break; }
    }
    if (h == HD_INVALID_HANDLE) push_error(HD_SCHEDULER_FULL, 0);
    pthread_mutex_unlock(&g_lock);
    return h;
}

void hdScheduleSynchronous(HDSchedulerCallback cb, void *data, HDushort prio) {
    (void)prio;
    while (cb(data) == HD_CALLBACK_CONTINUE) { /* run to completion in the caller */ }
}

void hdUnschedule(HDSchedulerHandle h) {
    pthread_mutex_lock(&g_lock);
    if (h < MAX_CALLBACKS) g.callbacks[h] = NULL;
    else push_error(HD_INVALID_VALUE, 0);
    pthread_mutex_unlock(&g_lock);
}

/* ------------------------------------------------- fake control and queries */
void fakehd_reset(void) {
    hdStopScheduler();
    pthread_mutex_lock(&g_lock);
    memset(&g, 0, sizeof g);
    g.max_force = 3.3;
    g.max_cont_force = 0.88;
    g.motor_temp = 0.2;
    g.rate = 1000;
    pthread_mutex_unlock(&g_lock);
}

#define SETTER(name, type, field) \
    void fakehd_set_##name(type v) { pthread_mutex_lock(&g_lock); g.field = v; pthread_mutex_unlock(&g_lock); }
SETTER(buttons, int, buttons)
SETTER(motor_temperature, double, motor_temp)
SETTER(max_force, double, max_force)
SETTER(stall, int, stall)
SETTER(init_failures, int, init_failures_pending)

void fakehd_inject_error(unsigned int code, int internal) {
    pthread_mutex_lock(&g_lock);
    push_error(code, internal);
    pthread_mutex_unlock(&g_lock);
}

void fakehd_last_force(double *out) {
    pthread_mutex_lock(&g_lock);
    memcpy(out, g.force, 3 * sizeof(double));
    pthread_mutex_unlock(&g_lock);
}

#define GETTER(name, type, expr) \
    type fakehd_##name(void) { pthread_mutex_lock(&g_lock); type r = (expr); pthread_mutex_unlock(&g_lock); return r; }
GETTER(forces_set, long, g.forces_set)
GETTER(forces_clamped, long, g.forces_clamped)
GETTER(forces_outside_frame, long, g.forces_outside_frame)
GETTER(max_force_norm_seen, double, g.max_force_norm_seen)
GETTER(frames, long, g.frames)
GETTER(init_calls, int, g.init_calls)
GETTER(disable_calls, int, g.disable_calls)
GETTER(initialised, int, g.initialised)
GETTER(running, int, g.running)
GETTER(callback_calls, long, g.callback_calls)
GETTER(pending_errors, int, g.n_errors)

int fakehd_enabled(unsigned int cap) {
    pthread_mutex_lock(&g_lock);
    int i = cap_index(cap);
    int r = i >= 0 ? g.enabled[i] : -1;
    pthread_mutex_unlock(&g_lock);
    return r;
}

int fakehd_enable_calls(unsigned int cap) {
    pthread_mutex_lock(&g_lock);
    int i = cap_index(cap);
    int r = i >= 0 ? g.enable_calls[i] : -1;
    pthread_mutex_unlock(&g_lock);
    return r;
}

void fakehd_init_name(char *out, int n) {
    pthread_mutex_lock(&g_lock);
    strncpy(out, g.init_name, (size_t)n - 1);
    out[n - 1] = '\0';
    pthread_mutex_unlock(&g_lock);
}
