/*
 * Timing harness of bench/bench_daqp.py: one solver of the mp-QP at every state. Usage:
 *   bench_daqp STATES MODE REPS OUT   STATES: raw float64 file of n x NX states;
 *                                     MODE: empc | daqp | daqplib (the solver built in, one of
 *                                     -DBENCH_EMPC, -DBENCH_DAQP, -DBENCH_DAQPLIB);
 *                                     OUT: per state int32 status, int32 iterations, NU doubles u
 * Times like bench/bench_c.c: one clock_gettime pair per evaluation, each state REPS times
 * (REPS 0: no timing) and its fastest kept, the slowest 1 % again up to RETIME_MAX times each
 * (within about a second), the median cost of an empty pair removed; prints
 * "n median p99 max overhead" in nanoseconds. The results are those of one more, untimed,
 * evaluation of every state.
 */
#define _POSIX_C_SOURCE 199309L
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#if defined(BENCH_EMPC)
#include "empc.h"
#define NX EMPC_NX
#define NU EMPC_NU
static int solve(const double *x, double *u, int *iterations)
{
    uint32_t region;
    const int status = (int)empc_evaluate(x, u, &region);
#ifdef EMPC_COUNT_STEPS
    *iterations = (int)empc_steps;
#else
    *iterations = -1;
#endif
    return status;
}
#elif defined(BENCH_DAQP)
#include "daqp_workspace.h"
#define NX DAQP_BENCH_NX
#define NU DAQP_BENCH_NU
static int solve(const double *x, double *u, int *iterations)
{
    return daqp_bench_solve(x, u, iterations);
}
#elif defined(BENCH_DAQPLIB)
#include "daqp_library.h"
#define NX DAQP_LIB_NX
#define NU DAQP_LIB_NU
static int solve(const double *x, double *u, int *iterations)
{
    return daqp_lib_solve(x, u, iterations);
}
#else
#error "build with one of -DBENCH_EMPC, -DBENCH_DAQP, -DBENCH_DAQPLIB"
#endif

static double now_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec * 1e9 + (double)ts.tv_nsec;
}

#define RETIME_MAX 100     /* runs per state of the slowest 1 %, at most ... */
#define RETIME_BUDGET 1e9  /* ... and about this many nanoseconds over all of them */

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

static volatile double sink;

/* The fastest of reps solves at state x, less the timer's overhead. */
static double fastest(const double *x, long reps, double overhead)
{
    double best = 1e300, sum = 0;
    long rep;
    for (rep = 0; rep < reps; ++rep) {
        double u[NU];
        int iterations;
        const double t0 = now_ns();
        const int status = solve(x, u, &iterations);
        const double t = now_ns() - t0 - overhead;
        best = t < best ? t : best;
        sum += u[0] + (double)status;
    }
    sink += sum;
    return best;
}

int main(int argc, char **argv)
{
    FILE *fh;
    long n, i, reps;
    double *states, *dt, overhead;
    struct timed *timed;
    if (argc != 5) {
        fprintf(stderr, "usage: %s STATES MODE REPS OUT\n", argv[0]);
        return 2;
    }
    reps = atol(argv[3]);
    fh = fopen(argv[1], "rb");
    if (fh == NULL) {
        perror(argv[1]);
        return 2;
    }
    fseek(fh, 0, SEEK_END);
    n = ftell(fh) / (long)(sizeof(double) * NX);
    fseek(fh, 0, SEEK_SET);
    states = malloc(sizeof(double) * NX * (size_t)n);
    dt = malloc(sizeof(double) * (size_t)n);
    timed = malloc(sizeof(struct timed) * (size_t)n);
    if (n < 1 || states == NULL || dt == NULL || timed == NULL
        || fread(states, sizeof(double) * NX, (size_t)n, fh) != (size_t)n) {
        fprintf(stderr, "cannot read %ld states\n", n);
        return 2;
    }
    fclose(fh);
    if (reps > 0) {
        for (i = 0; i < n; ++i) {
            const double t0 = now_ns();
            dt[i] = now_ns() - t0;
        }
        qsort(dt, (size_t)n, sizeof(double), cmp_double);
        overhead = dt[n / 2];
        for (i = 0; i < n; ++i) {
            timed[i].t = fastest(states + i * NX, reps, overhead);
            timed[i].i = i;
        }
        qsort(timed, (size_t)n, sizeof(struct timed), cmp_timed);
        for (i = n - 1 - n / 100; i < n; ++i) {
            const double share = RETIME_BUDGET / (double)(n / 100 + 1) / (timed[i].t + 1);
            const long runs = share < RETIME_MAX ? (long)share : RETIME_MAX;
            const double t = fastest(states + timed[i].i * NX, runs, overhead);
            timed[i].t = t < timed[i].t ? t : timed[i].t;
        }
        for (i = 0; i < n; ++i) {
            dt[i] = timed[i].t;
        }
        qsort(dt, (size_t)n, sizeof(double), cmp_double);
        printf("%ld %.1f %.1f %.1f %.1f\n", n, dt[n / 2], dt[(long)(0.99 * (double)(n - 1))],
               dt[n - 1], overhead);
    } else {
        printf("%ld 0 0 0 0\n", n);
    }
    fh = fopen(argv[4], "wb");
    if (fh == NULL) {
        perror(argv[4]);
        return 2;
    }
    for (i = 0; i < n; ++i) {
        double u[NU];
        int iterations = 0;
        int32_t rec[2];
        rec[0] = (int32_t)solve(states + i * NX, u, &iterations);
        rec[1] = (int32_t)iterations;
        if (fwrite(rec, sizeof rec, 1, fh) != 1 || fwrite(u, sizeof u, 1, fh) != 1) {
            fprintf(stderr, "cannot write %s\n", argv[4]);
            return 2;
        }
    }
    fclose(fh);
    free(states);
    free(dt);
    free(timed);
    return 0;
}
