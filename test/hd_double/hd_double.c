/* A test double of OpenHaptics' libHD.so: the ABI of the HD calls pd_teleop uses.
 *
 * Built by the test suite (cc -shared -fPIC -pthread). It simulates one or two PHANTOMs:
 * each joint is a damped inertia driven by the torque last committed (hdEndFrame), the
 * scheduler is a thread calling the scheduled callbacks at the scheduler rate, torques are
 * recorded, and errors can be injected through the hdDouble* functions (not part of HD).
 *
 * Units as the real API: joint and gimbal angles in rad, joint 3 the ABSOLUTE parallelogram
 * angle, torques in mN m, positions in mm, HD_CURRENT_TRANSFORM column-major.
 */
#include <math.h>
#include <pthread.h>
#include <sched.h>
#include <stdio.h>
#include <string.h>
#include <time.h>
#include <unistd.h>

typedef unsigned int HHD;
typedef unsigned int HDenum;
typedef unsigned int HDerror;
typedef unsigned int HDCallbackCode;
typedef unsigned long HDSchedulerHandle;
typedef HDCallbackCode (*HDSchedulerCallback)(void *);
typedef struct { HDerror errorCode; int internalErrorCode; HHD hHD; } HDErrorInfo;

#define HD_SUCCESS 0x0000
#define HD_INVALID_ENUM 0x0100
#define HD_INVALID_VALUE 0x0101
#define HD_INVALID_INPUT_TYPE 0x0103
#define HD_BAD_HANDLE 0x0104
#define HD_WARM_MOTORS 0x0200
#define HD_EXCEEDED_MAX_FORCE 0x0201
#define HD_DEVICE_FAULT 0x0300
#define HD_DEVICE_ALREADY_INITIATED 0x0301
#define HD_COMM_ERROR 0x0302
#define HD_ILLEGAL_BEGIN 0x0400
#define HD_ILLEGAL_END 0x0401
#define HD_FRAME_ERROR 0x0402
#define HD_INVALID_HANDLE 0xFFFFFFFFu
#define HD_CALLBACK_DONE 0
#define HD_CALLBACK_CONTINUE 1

#define HD_CURRENT_TRANSFORM 0x2052
#define HD_CURRENT_JOINT_ANGLES 0x2100
#define HD_CURRENT_GIMBAL_ANGLES 0x2150
#define HD_CURRENT_JOINT_TORQUE 0x2703
#define HD_CURRENT_GIMBAL_TORQUE 0x2704
#define HD_UPDATE_RATE 0x2600
#define HD_FORCE_OUTPUT 0x4000
#define HD_CALIBRATION_OK 0x5000
#define HD_CALIBRATION_NEEDS_UPDATE 0x5001
#define HD_CALIBRATION_NEEDS_MANUAL_INPUT 0x5002

#define MAX_DEV 2
#define MAX_CB 8

typedef struct {
    char name[64];
    int open;
    double q[6], v[6];             /* device angles (joint 3 absolute) and rates */
    double cmd[6];                  /* torques set in the current frame [mN m] */
    double applied[6];              /* torques committed at the last hdEndFrame [mN m] */
    int force_output;
    int in_frame;
    long frames;
    double max_abs_applied[6];
    long nonzero_without_force;     /* frames committed with torque while output disabled */
} Device;

static Device dev[MAX_DEV];
static int n_dev = 0;
static int current = -1;
static HDErrorInfo last_error = {HD_SUCCESS, 0, 0};
static int calibration = HD_CALIBRATION_OK;
static int missing = 0;
static HDerror fault_code = 0;     /* injected at the next hdEndFrame */
static double rate = 1000.0;

static struct { HDSchedulerCallback cb; void *data; int live; } cbs[MAX_CB];
static pthread_t sched_thread;
static volatile int sched_running = 0;
static pthread_mutex_t lock = PTHREAD_MUTEX_INITIALIZER;
static pthread_mutex_t sched_lock = PTHREAD_MUTEX_INITIALIZER;   /* held while callbacks run */
static double periods_max = 0.0;

static void set_error(HDerror code, int internal) {
    last_error.errorCode = code;
    last_error.internalErrorCode = internal;
    last_error.hHD = current >= 0 ? (HHD)current : HD_INVALID_HANDLE;
}

/* ---- the test's controls (not HD) ------------------------------------------------------ */
void hdDoubleReset(void) {
    memset(dev, 0, sizeof dev);
    n_dev = 0; current = -1; calibration = HD_CALIBRATION_OK; missing = 0; fault_code = 0;
    last_error.errorCode = HD_SUCCESS;
    rate = 1000.0;
}
void hdDoubleSetCalibration(int state) { calibration = state; }
void hdDoubleSetMissing(int m) { missing = m; }
void hdDoubleInjectFault(unsigned int code) { fault_code = code; }
void hdDoubleSetAngles(unsigned int h, const double *q) { memcpy(dev[h].q, q, sizeof dev[h].q); }
void hdDoubleGetApplied(unsigned int h, double *out) {
    pthread_mutex_lock(&lock); memcpy(out, dev[h].applied, 6 * sizeof(double)); pthread_mutex_unlock(&lock);
}
void hdDoubleGetMaxApplied(unsigned int h, double *out) { memcpy(out, dev[h].max_abs_applied, 6 * sizeof(double)); }
long hdDoubleFrames(unsigned int h) { return dev[h].frames; }
long hdDoubleNonzeroWithoutForce(unsigned int h) { return dev[h].nonzero_without_force; }
int hdDoubleForceOutput(unsigned int h) { return dev[h].force_output; }
double hdDoubleMaxPeriod(void) { return periods_max; }

/* ---- devices --------------------------------------------------------------------------- */
HHD hdInitDevice(const char *name) {
    const char *n = name ? name : "Default PHANToM";
    int slot = -1;
    for (int i = 0; i < n_dev; ++i) {
        if (dev[i].open && strcmp(dev[i].name, n) == 0) { set_error(HD_DEVICE_ALREADY_INITIATED, 0); return HD_INVALID_HANDLE; }
        if (!dev[i].open && slot < 0) slot = i;       /* a disabled device's handle is reused */
    }
    if (slot < 0) slot = n_dev;
    if (missing || slot >= MAX_DEV) { set_error(HD_COMM_ERROR, -1); return HD_INVALID_HANDLE; }
    Device *d = &dev[slot];
    memset(d, 0, sizeof *d);
    snprintf(d->name, sizeof d->name, "%s", n);
    d->open = 1;
    d->q[1] = 0.1; d->q[2] = 0.3;   /* a pose away from the home singularity */
    current = slot;
    if (slot == n_dev) n_dev++;
    return (HHD)slot;
}
void hdDisableDevice(HHD h) { if (h < (HHD)n_dev) { dev[h].open = 0; dev[h].force_output = 0; } }
void hdMakeCurrentDevice(HHD h) { if (h >= (HHD)n_dev || !dev[h].open) set_error(HD_BAD_HANDLE, 0); else current = (int)h; }
HHD hdGetCurrentDevice(void) { return current >= 0 ? (HHD)current : HD_INVALID_HANDLE; }
HDErrorInfo hdGetError(void) { HDErrorInfo e = last_error; last_error.errorCode = HD_SUCCESS; return e; }
const char *hdGetErrorString(HDerror code) {
    switch (code) {
    case HD_SUCCESS: return "No error";
    case HD_DEVICE_FAULT: return "Device fault";
    case HD_COMM_ERROR: return "Communication error";
    case HD_EXCEEDED_MAX_FORCE: return "Exceeded max force";
    case HD_WARM_MOTORS: return "Motors are warm";
    case HD_BAD_HANDLE: return "Bad handle";
    case HD_ILLEGAL_BEGIN: return "Illegal begin frame";
    default: return "Unknown error";
    }
}
void hdEnable(HDenum cap) { if (cap == HD_FORCE_OUTPUT && current >= 0) dev[current].force_output = 1; }
void hdDisable(HDenum cap) { if (cap == HD_FORCE_OUTPUT && current >= 0) dev[current].force_output = 0; }
unsigned char hdIsEnabled(HDenum cap) { return cap == HD_FORCE_OUTPUT && current >= 0 && dev[current].force_output; }
int hdCheckCalibration(void) { return calibration; }
void hdUpdateCalibration(int style) { (void)style; if (calibration == HD_CALIBRATION_NEEDS_UPDATE) calibration = HD_CALIBRATION_OK; }

void hdBeginFrame(HHD h) {
    if (h >= (HHD)n_dev || !dev[h].open) { set_error(HD_BAD_HANDLE, 0); return; }
    if (dev[h].in_frame) { set_error(HD_ILLEGAL_BEGIN, 0); return; }
    dev[h].in_frame = 1;
    memset(dev[h].cmd, 0, sizeof dev[h].cmd);
    current = (int)h;
}
void hdEndFrame(HHD h) {
    if (h >= (HHD)n_dev || !dev[h].in_frame) { set_error(HD_ILLEGAL_END, 0); return; }
    Device *d = &dev[h];
    d->in_frame = 0;
    if (fault_code) { set_error(fault_code, 42); fault_code = 0; }
    pthread_mutex_lock(&lock);
    int nonzero = 0;
    for (int i = 0; i < 6; ++i) {
        d->applied[i] = d->force_output ? d->cmd[i] : 0.0;
        if (d->cmd[i] != 0.0) nonzero = 1;
        if (fabs(d->applied[i]) > d->max_abs_applied[i]) d->max_abs_applied[i] = fabs(d->applied[i]);
    }
    if (nonzero && !d->force_output) d->nonzero_without_force++;
    pthread_mutex_unlock(&lock);
    /* a damped inertia per joint: I q'' = tau - b q' (SI), one step of 1/rate */
    const double I[6] = {2e-3, 2e-3, 2e-3, 5e-5, 5e-5, 2e-5}, b[6] = {0.02, 0.02, 0.02, 5e-4, 5e-4, 2e-4};
    double dt = 1.0 / rate;
    for (int i = 0; i < 6; ++i) {
        d->v[i] += dt * (d->applied[i] * 1e-3 - b[i] * d->v[i]) / I[i];
        d->q[i] += dt * d->v[i];
    }
    d->frames++;
}
void hdGetDoublev(HDenum what, double *out) {
    if (current < 0) { set_error(HD_BAD_HANDLE, 0); return; }
    Device *d = &dev[current];
    switch (what) {
    case HD_CURRENT_JOINT_ANGLES: out[0] = d->q[0]; out[1] = d->q[1]; out[2] = d->q[2]; break;
    case HD_CURRENT_GIMBAL_ANGLES: out[0] = d->q[3]; out[1] = d->q[4]; out[2] = d->q[5]; break;
    case HD_UPDATE_RATE: out[0] = rate; break;
    case HD_CURRENT_TRANSFORM: {
        /* wrist point of the public calibration FK (HD frame, mm), identity rotation */
        double l1 = 210.0, l2 = 210.0, q1 = d->q[0], q2 = d->q[1], q3 = d->q[2];
        memset(out, 0, 16 * sizeof(double));
        out[0] = out[5] = out[10] = out[15] = 1.0;
        out[12] = -sin(q1) * (l1 * cos(q2) + l2 * sin(q3));
        out[13] = l2 - l2 * cos(q3) + l1 * sin(q2);
        out[14] = -l1 + cos(q1) * (l1 * cos(q2) + l2 * sin(q3));
        break;
    }
    default: set_error(HD_INVALID_ENUM, (int)what);
    }
}
void hdGetIntegerv(HDenum what, int *out) { (void)what; out[0] = 0; set_error(HD_INVALID_ENUM, (int)what); }
void hdSetDoublev(HDenum what, const double *v) {
    if (current < 0 || !dev[current].in_frame) { set_error(HD_ILLEGAL_BEGIN, 0); return; }
    Device *d = &dev[current];
    if (what == HD_CURRENT_JOINT_TORQUE) { d->cmd[0] = v[0]; d->cmd[1] = v[1]; d->cmd[2] = v[2]; }
    else if (what == HD_CURRENT_GIMBAL_TORQUE) { d->cmd[3] = v[0]; d->cmd[4] = v[1]; d->cmd[5] = v[2]; }
    else set_error(HD_INVALID_ENUM, (int)what);
}

/* ---- scheduler ------------------------------------------------------------------------- */
static double now_s(void) { struct timespec t; clock_gettime(CLOCK_MONOTONIC, &t); return t.tv_sec + 1e-9 * t.tv_nsec; }

static void *scheduler(void *arg) {
    (void)arg;
    /* like the HD scheduler: a real-time thread where permitted (root, CAP_SYS_NICE) */
    struct sched_param sp = {.sched_priority = 80};
    pthread_setschedparam(pthread_self(), SCHED_FIFO, &sp);
    struct timespec next; clock_gettime(CLOCK_MONOTONIC, &next);
    double last = now_s();
    long step = (long)(1e9 / rate);
    while (sched_running) {
        next.tv_nsec += step;
        while (next.tv_nsec >= 1000000000L) { next.tv_nsec -= 1000000000L; next.tv_sec++; }
        clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &next, NULL);
        double t = now_s();
        if (t - last > periods_max) periods_max = t - last;
        last = t;
        pthread_mutex_lock(&sched_lock);
        for (int i = 0; i < MAX_CB; ++i)
            if (cbs[i].live && cbs[i].cb(cbs[i].data) == HD_CALLBACK_DONE) cbs[i].live = 0;
        pthread_mutex_unlock(&sched_lock);
    }
    return NULL;
}
void hdSetSchedulerRate(unsigned long r) { rate = (double)r; }
void hdStartScheduler(void) {
    if (sched_running) return;
    sched_running = 1; periods_max = 0.0;
    pthread_create(&sched_thread, NULL, scheduler, NULL);
}
void hdStopScheduler(void) {
    if (!sched_running) return;
    sched_running = 0;
    pthread_join(sched_thread, NULL);
}
HDSchedulerHandle hdScheduleAsynchronous(HDSchedulerCallback cb, void *data, unsigned short prio) {
    (void)prio;
    for (int i = 0; i < MAX_CB; ++i)
        if (!cbs[i].live) { cbs[i].cb = cb; cbs[i].data = data; cbs[i].live = 1; return (HDSchedulerHandle)i; }
    return (HDSchedulerHandle)-1;
}
void hdUnschedule(HDSchedulerHandle h) {   /* returns once the callback is not running */
    pthread_mutex_lock(&sched_lock);
    if (h < MAX_CB) cbs[h].live = 0;
    pthread_mutex_unlock(&sched_lock);
}
