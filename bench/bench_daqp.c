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

#include "bench_timing.h"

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

static volatile double sink;

/* The fastest of reps solves of state i (ctx: the states), less the timer's overhead. */
static double fastest(long i, long reps, double overhead, void *ctx)
{
    const double *x = (const double *)ctx + i * NX;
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
        double q[3];
        overhead = timer_overhead(n, dt);
        time_states(n, reps, overhead, fastest, states, timed, dt, q);
        printf("%ld %.1f %.1f %.1f %.1f\n", n, q[0], q[1], q[2], overhead);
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
