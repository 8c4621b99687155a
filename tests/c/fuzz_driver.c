/*
 * Hostile-input driver for firmware emitted with prefix "empc": random states in and around the
 * box, and entries replaced by NaN, +-Inf, huge values, denormals and -0.0. It checks the
 * header's contract (status range, u = 0 for non-finite input, finite u otherwise) and is meant
 * to run under -fsanitize=address,undefined. Usage: fuzz_driver [n_samples]. Exit 1 on a
 * contract violation.
 */
#include "empc.h"

#include <float.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>

#if EMPC_HAS_BST
#define FAST_LIMIT EMPC_N_LEAVES
#elif EMPC_HAS_ACTIVE_SET
#define FAST_LIMIT (EMPC_N_REGIONS + 1) /* N_REGIONS: optimal, no stored region's active set */
#else
#define FAST_LIMIT EMPC_N_REGIONS
#endif
#if EMPC_HAS_ACTIVE_SET
#define LOWEST_STATUS EMPC_UNCERTIFIED
#else
#define LOWEST_STATUS EMPC_NONFINITE
#endif

static uint64_t rng_state = 0x9E3779B97F4A7C15ULL;

static uint64_t next_u64(void)
{
    rng_state ^= rng_state << 13;
    rng_state ^= rng_state >> 7;
    rng_state ^= rng_state << 17;
    return rng_state;
}

static double uniform(void)
{
    return (double)(next_u64() >> 11) * (1.0 / 9007199254740992.0);
}

/* A value for entry j: mostly in (or a little around) the box, sometimes hostile. */
static empc_real entry(int j, int hostile)
{
    const double lo = empc_tables.theta_lb[j], hi = empc_tables.theta_ub[j];
    const double width = hi - lo;
    if (hostile) {
        switch (next_u64() % 10) {
        case 0: return (empc_real)NAN;
        case 1: return (empc_real)INFINITY;
        case 2: return (empc_real)-INFINITY;
#if EMPC_REAL_IS_DOUBLE
        case 3: return 1e300;
        case 4: return -DBL_MAX;
        case 5: return 4.9406564584124654e-324; /* smallest denormal */
#else
        case 3: return 3e38f;
        case 4: return -FLT_MAX;
        case 5: return 1.40129846e-45f; /* smallest denormal */
#endif
        case 6: return (empc_real)-0.0;
        case 7: return (empc_real)(hi + 1e-3 * width);
        default: break;
        }
    }
    return (empc_real)(lo - 0.1 * width + 1.2 * width * uniform());
}

/* `limit`: statuses >= 0 are below it (regions for the sequential search, leaves for the tree,
 * regions or N_REGIONS for the active-set search). */
static int check(const char *name, int status, int limit, const empc_real x[EMPC_NX],
                 const empc_real u[EMPC_NU])
{
    int j, finite_in = 1, finite_out = 1, zero_out = 1;
    for (j = 0; j < EMPC_NX; ++j) {
        finite_in &= isfinite(x[j]) != 0;
    }
    for (j = 0; j < EMPC_NU; ++j) {
        finite_out &= isfinite(u[j]) != 0;
        zero_out &= u[j] == 0;
    }
    if (status < LOWEST_STATUS || status >= limit
        || (status == EMPC_NONFINITE) != !finite_in
        || (status == EMPC_NONFINITE && !zero_out) || (finite_in && !finite_out)) {
        fprintf(stderr, "%s: contract violated (status %d)\n", name, status);
        return 1;
    }
    return 0;
}

int main(int argc, char **argv)
{
    const long n = argc > 1 ? atol(argv[1]) : 100000;
    long i, failures = 0, counts[4] = {0, 0, 0, 0};
    for (i = 0; i < n; ++i) {
        empc_real x[EMPC_NX], u[EMPC_NU];
        const int hostile = (int)(i % 2);
        int j, status;
        for (j = 0; j < EMPC_NX; ++j) {
            x[j] = entry(j, hostile && next_u64() % 3 == 0);
        }
        status = empc_evaluate(x, u);
        failures += check("evaluate", status, FAST_LIMIT, x, u);
        counts[status >= 0 ? 0 : -status] += 1;
#if EMPC_HAS_BST
        status = empc_evaluate_tree(x, u);
        failures += check("evaluate_tree", status, EMPC_N_LEAVES, x, u);
#endif
#if EMPC_HAS_ACTIVE_SET
        status = empc_evaluate_active_set(x, u);
        failures += check("evaluate_active_set", status, EMPC_N_REGIONS + 1, x, u);
#endif
#if EMPC_HAS_SEQUENTIAL
        status = empc_evaluate_sequential(x, u);
        failures += check("evaluate_sequential", status, EMPC_N_REGIONS, x, u);
#endif
    }
    printf("samples %ld inside %ld outside %ld nonfinite %ld uncertified %ld failures %ld\n", n,
           counts[0], counts[1], counts[2], counts[3], failures);
    return failures != 0;
}
