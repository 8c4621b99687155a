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

#include "bench_timing.h"

typedef empc_status (*search_fn)(const empc_real *, empc_real *, uint32_t *);

struct run {
    search_fn fn;
    const empc_real *states;
    double checksum;
};

/* The fastest of reps evaluations of state i, less the timer's overhead. */
static double fastest(long i, long reps, double overhead, void *ctx)
{
    struct run *r = ctx;
    const empc_real *x = r->states + i * EMPC_NX;
    double best = 1e300;
    long rep;
    for (rep = 0; rep < reps; ++rep) {
        empc_real u[EMPC_NU];
        const double t0 = now_ns();
        uint32_t region;
        const empc_status status = r->fn(x, u, &region);
        const double t = now_ns() - t0 - overhead;
        best = t < best ? t : best;
        r->checksum += (double)u[0] + (double)status + (double)region;
    }
    return best;
}

int main(int argc, char **argv)
{
    FILE *fh;
    long n, i, reps;
    double *raw, *dt, overhead, q[3];
    struct run run = {NULL, NULL, 0.0};
    struct timed *timed;
    empc_real *states;
    if (argc != 3 && argc != 4) {
        fprintf(stderr, "usage: %s STATES bst|activeset|seq [REPS]\n", argv[0]);
        return 2;
    }
    reps = argc == 4 ? atol(argv[3]) : 3;
    reps = reps < 1 ? 1 : reps;
#if EMPC_HAS_BST
    if (strcmp(argv[2], "bst") == 0) {
        run.fn = empc_evaluate_tree;
    }
#endif
#if EMPC_HAS_ACTIVE_SET
    if (strcmp(argv[2], "activeset") == 0) {
        run.fn = empc_evaluate_active_set;
    }
#endif
#if EMPC_HAS_SEQUENTIAL
    if (strcmp(argv[2], "seq") == 0) {
        run.fn = empc_evaluate_sequential;
    }
#endif
    if (run.fn == NULL) {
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
    overhead = timer_overhead(n, dt);
    run.states = states;
    time_states(n, reps, overhead, fastest, &run, timed, dt, q);
    printf("%ld %.1f %.1f %.1f %.1f %.17g\n", n, q[0], q[1], q[2], overhead, run.checksum);
    free(raw);
    free(states);
    free(dt);
    free(timed);
    return 0;
}
