/*
 * Timing harness for firmware emitted with prefix "empc". Usage:
 *   bench_c STATES MODE [REPS]   STATES: raw float64 file of n x EMPC_NX states;
 *                                MODE: bst | activeset | seq (the searches emitted)
 * Times every evaluation with clock_gettime(CLOCK_MONOTONIC), REPS times per state (default 3),
 * keeps each state's fastest, then times the slowest 1 % of states again (up to RETIME_MAX times
 * each, within about a second) and keeps the fastest of all: the code is deterministic, so a state's cost is its fastest run, and
 * on a shared machine an interrupt or a preemption during all three first runs of one state
 * would otherwise pass for the code's worst case. Subtracts the median cost of an empty timing
 * pair and prints "n median p99 max overhead checksum" over states in nanoseconds. With
 * -fopenmp the sequential search uses OMP_NUM_THREADS threads.
 */
#define _POSIX_C_SOURCE 199309L
#include "empc.h"

#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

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

/* The fastest of reps evaluations of state x, less the timer's overhead. */
typedef empc_status (*search_fn)(const empc_real *, empc_real *, uint32_t *);

static double fastest(search_fn fn, const empc_real *x, long reps,
                      double overhead, double *checksum)
{
    double best = 1e300;
    long rep;
    for (rep = 0; rep < reps; ++rep) {
        empc_real u[EMPC_NU];
        const double t0 = now_ns();
        uint32_t region;
        const empc_status status = fn(x, u, &region);
        const double t = now_ns() - t0 - overhead;
        best = t < best ? t : best;
        *checksum += (double)u[0] + (double)status + (double)region;
    }
    return best;
}

int main(int argc, char **argv)
{
    FILE *fh;
    long n, i, reps;
    double *raw, *dt, overhead, checksum = 0;
    struct timed *timed;
    empc_real *states;
    search_fn fn = NULL;
    if (argc != 3 && argc != 4) {
        fprintf(stderr, "usage: %s STATES bst|activeset|seq [REPS]\n", argv[0]);
        return 2;
    }
    reps = argc == 4 ? atol(argv[3]) : 3;
    reps = reps < 1 ? 1 : reps;
#if EMPC_HAS_BST
    if (strcmp(argv[2], "bst") == 0) {
        fn = empc_evaluate_tree;
    }
#endif
#if EMPC_HAS_ACTIVE_SET
    if (strcmp(argv[2], "activeset") == 0) {
        fn = empc_evaluate_active_set;
    }
#endif
#if EMPC_HAS_SEQUENTIAL
    if (strcmp(argv[2], "seq") == 0) {
        fn = empc_evaluate_sequential;
    }
#endif
    if (fn == NULL) {
        fprintf(stderr, "%s: search %s was not emitted\n", argv[0], argv[2]);
        return 2;
    }
    fh = fopen(argv[1], "rb");
    if (fh == NULL) {
        perror(argv[1]);
        return 2;
    }
    fseek(fh, 0, SEEK_END);
    n = ftell(fh) / (long)(sizeof(double) * EMPC_NX);
    fseek(fh, 0, SEEK_SET);
    raw = malloc(sizeof(double) * EMPC_NX * (size_t)n);
    states = malloc(sizeof(empc_real) * EMPC_NX * (size_t)n);
    dt = malloc(sizeof(double) * (size_t)n);
    timed = malloc(sizeof(struct timed) * (size_t)n);
    if (raw == NULL || states == NULL || dt == NULL || timed == NULL
        || fread(raw, sizeof(double) * EMPC_NX, (size_t)n, fh) != (size_t)n) {
        fprintf(stderr, "cannot read %ld states\n", n);
        return 2;
    }
    fclose(fh);
    for (i = 0; i < n * EMPC_NX; ++i) {
        states[i] = (empc_real)raw[i];
    }
    for (i = 0; i < n; ++i) {
        const double t0 = now_ns();
        dt[i] = now_ns() - t0;
    }
    qsort(dt, (size_t)n, sizeof(double), cmp_double);
    overhead = dt[n / 2];
    for (i = 0; i < n; ++i) {
        timed[i].t = fastest(fn, states + i * EMPC_NX, reps, overhead, &checksum);
        timed[i].i = i;
    }
    qsort(timed, (size_t)n, sizeof(struct timed), cmp_timed);
    for (i = n - 1 - n / 100; i < n; ++i) {
        const double share = RETIME_BUDGET / (double)(n / 100 + 1) / (timed[i].t + 1);
        const long runs = share < RETIME_MAX ? (long)share : RETIME_MAX;
        const double t = fastest(fn, states + timed[i].i * EMPC_NX, runs, overhead, &checksum);
        timed[i].t = t < timed[i].t ? t : timed[i].t;
    }
    for (i = 0; i < n; ++i) {
        dt[i] = timed[i].t;
    }
    qsort(dt, (size_t)n, sizeof(double), cmp_double);
    printf("%ld %.1f %.1f %.1f %.1f %.17g\n", n, dt[n / 2], dt[(long)(0.99 * (double)(n - 1))],
           dt[n - 1], overhead, checksum);
    free(raw);
    free(states);
    free(dt);
    free(timed);
    return 0;
}
