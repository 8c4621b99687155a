/*
 * The timing protocol of the C benchmarks (bench_c.c, bench_daqp.c): one clock_gettime pair per
 * evaluation, its median cost subtracted; each state's fastest of REPS evaluations, then the
 * slowest 1 % again up to RETIME_MAX times (within RETIME_BUDGET ns in all), so that the maximum
 * is the slowest state's cost and not the machine's worst preemption.
 */
#ifndef BENCH_TIMING_H
#define BENCH_TIMING_H

#include <stdlib.h>
#include <time.h>

#define RETIME_MAX 100     /* runs per state of the slowest 1 %, at most ... */
#define RETIME_BUDGET 1e9  /* ... and about this many nanoseconds over all of them */

static double now_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec * 1e9 + (double)ts.tv_nsec;
}

struct timed {
    double t;
    long i;
};

static int cmp_double(const void *a, const void *b)
{
    const double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

static int cmp_timed(const void *a, const void *b)
{
    return cmp_double(&((const struct timed *)a)->t, &((const struct timed *)b)->t);
}

/* The fastest of reps evaluations of state i, less the timer's overhead. */
typedef double (*fastest_fn)(long i, long reps, double overhead, void *ctx);

/* The median cost of a timer pair, over n pairs (dt: n doubles of scratch). */
static double timer_overhead(long n, double *dt)
{
    long i;
    for (i = 0; i < n; ++i) {
        const double t0 = now_ns();
        dt[i] = now_ns() - t0;
    }
    qsort(dt, (size_t)n, sizeof(double), cmp_double);
    return dt[n / 2];
}

/* Time n states by the protocol above; q: median, 99th percentile and maximum (timed and dt:
 * n entries of scratch each). */
static void time_states(long n, long reps, double overhead, fastest_fn fastest, void *ctx,
                        struct timed *timed, double *dt, double q[3])
{
    long i;
    for (i = 0; i < n; ++i) {
        timed[i].t = fastest(i, reps, overhead, ctx);
        timed[i].i = i;
    }
    qsort(timed, (size_t)n, sizeof(struct timed), cmp_timed);
    for (i = n - 1 - n / 100; i < n; ++i) {
        const double share = RETIME_BUDGET / (double)(n / 100 + 1) / (timed[i].t + 1);
        const long runs = share < RETIME_MAX ? (long)share : RETIME_MAX;
        const double t = fastest(timed[i].i, runs, overhead, ctx);
        timed[i].t = t < timed[i].t ? t : timed[i].t;
    }
    for (i = 0; i < n; ++i) {
        dt[i] = timed[i].t;
    }
    qsort(dt, (size_t)n, sizeof(double), cmp_double);
    q[0] = dt[n / 2];
    q[1] = dt[(long)(0.99 * (double)(n - 1))];
    q[2] = dt[n - 1];
}

#endif
