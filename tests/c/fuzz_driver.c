/*
 * Hostile-input driver for firmware emitted with prefix "empc", meant to run under
 * -fsanitize=address,undefined. Usage: fuzz_driver SEEDS N [STREAM]
 *
 * SEEDS is a raw float64 file: theta_lb[NX], theta_ub[NX], u_lb[NU], u_ub[NU] (+-inf where the
 * firmware has no input bounds), then seed points of NX entries each (points on the partition's
 * facets and at its vertices). Each search emitted is called on the same N inputs: box points
 * and a little around the box, seed points as they are and nudged by one ulp per entry, box
 * bounds and one ulp beyond them, and any of these with entries replaced by NaN, +-Inf, +-0,
 * denormals, +-DBL_MAX, +-FLT_MAX, +-1e300 (the whole vector too). The header's contract is
 * checked on every call: a status of the enum, a region below N_REGIONS when it is OK and
 * NO_REGION otherwise, NONFINITE exactly for non-finite input with u = 0 (clamped to the bounds),
 * and u finite and within [u_lb, u_ub]. STREAM (default 0) selects
 * the random stream, so that runs in parallel draw different inputs. Prints one line of counts
 * per search; exit 1 on a contract violation.
 */
#include "empc.h"

#include <float.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>

#if EMPC_REAL_IS_DOUBLE
#define NEXT_ nextafter
#define REAL_MAX_ DBL_MAX
#else
#define NEXT_ nextafterf
#define REAL_MAX_ FLT_MAX
#endif

typedef empc_status (*search_fn)(const empc_real *, empc_real *, uint32_t *);

struct search {
    const char *name;
    search_fn fn;
    long counts[5]; /* OK, OUTSIDE, NONFINITE, UNCERTIFIED (-status), CERTIFIED_OUTSIDE (4) */
    long failures;
};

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

static double lb[EMPC_NX], ub[EMPC_NX], u_lb[EMPC_NU], u_ub[EMPC_NU];
static double *seeds;
static long n_seeds;

/* A value no state should take, as empc_real (in float, DBL_MAX and 1e300 become inf). */
static empc_real special(void)
{
    static const double values[] = {
        NAN, INFINITY, -INFINITY, 0.0, -0.0, 4.9406564584124654e-324, -4.9406564584124654e-324,
        DBL_MAX, -DBL_MAX, FLT_MAX, -FLT_MAX, 1e300, -1e300, 1.40129846e-45, -1.40129846e-45,
    };
    const double v = values[next_u64() % (sizeof values / sizeof values[0])];
    return fabs(v) > REAL_MAX_ ? (empc_real)copysign(INFINITY, v) : (empc_real)v;
}

/* Input i: its kind cycles through the cases of the header comment. */
static void draw(long i, empc_real x[EMPC_NX])
{
    const double *seed = n_seeds > 0 ? seeds + (long)(next_u64() % (uint64_t)n_seeds) * EMPC_NX : lb;
    int j;
    for (j = 0; j < EMPC_NX; ++j) {
        const double width = ub[j] - lb[j];
        switch (i % 6) {
        case 0: /* the box and 10 % around it */
            x[j] = (empc_real)(lb[j] - 0.1 * width + 1.2 * width * uniform());
            break;
        case 1: /* a facet or vertex point */
            x[j] = (empc_real)seed[j];
            break;
        case 2: /* the same, one ulp away in a random direction */
            x[j] = NEXT_((empc_real)seed[j], next_u64() % 2 ? (empc_real)INFINITY : (empc_real)-INFINITY);
            break;
        default: { /* a box bound, or one ulp beyond or inside it */
            const empc_real bound = (empc_real)(next_u64() % 2 ? ub[j] : lb[j]);
            const uint64_t step = next_u64() % 3;
            x[j] = step == 0 ? bound : NEXT_(bound, step == 1 ? (empc_real)INFINITY : (empc_real)-INFINITY);
            break;
        }
        }
    }
    if (i % 6 == 4) { /* some entries hostile */
        for (j = 0; j < EMPC_NX; ++j) {
            if (next_u64() % 3 == 0) {
                x[j] = special();
            }
        }
    } else if (i % 6 == 5) { /* every entry the same hostile value */
        const empc_real v = special();
        for (j = 0; j < EMPC_NX; ++j) {
            x[j] = v;
        }
    }
}

static void check(struct search *s, const empc_real x[EMPC_NX])
{
    empc_real u[EMPC_NU];
    uint32_t region = 0xDEADBEEFu;
    int j, finite_in = 1, ok = 1;
    const empc_status status = s->fn(x, u, &region);
    for (j = 0; j < EMPC_NX; ++j) {
        finite_in &= isfinite(x[j]) != 0;
    }
    for (j = 0; j < EMPC_NU; ++j) {
        const double zero = 0.0 < u_lb[j] ? u_lb[j] : (0.0 > u_ub[j] ? u_ub[j] : 0.0);
        ok &= isfinite(u[j]) && u[j] >= u_lb[j] && u[j] <= u_ub[j];
        ok &= status != EMPC_NONFINITE || u[j] == (empc_real)zero;
    }
    ok &= (status == EMPC_OK || status == EMPC_CERTIFIED_OUTSIDE || status == EMPC_OUTSIDE
           || status == EMPC_NONFINITE || status == EMPC_UNCERTIFIED)
          && (status == EMPC_NONFINITE) == !finite_in;
    ok &= status == EMPC_OK ? region <= EMPC_NO_REGION : region == EMPC_NO_REGION;
    if (!ok) {
        if (s->failures < 10) {
            fprintf(stderr, "%s: contract violated (status %d, region %lu) at x =", s->name,
                    (int)status, (unsigned long)region);
            for (j = 0; j < EMPC_NX; ++j) {
                fprintf(stderr, " %.17g", (double)x[j]);
            }
            fprintf(stderr, "\n");
        }
        s->failures += 1;
        return;
    }
    s->counts[status == EMPC_CERTIFIED_OUTSIDE ? 4 : -(int)status] += 1;
}

static int read_seeds(const char *path)
{
    FILE *fh = fopen(path, "rb");
    long size;
    if (fh == NULL || fseek(fh, 0, SEEK_END) != 0 || (size = ftell(fh)) < 0 || fseek(fh, 0, SEEK_SET) != 0) {
        return 0;
    }
    n_seeds = size / (long)sizeof(double) - 2 * (EMPC_NX + EMPC_NU);
    n_seeds = n_seeds > 0 ? n_seeds / EMPC_NX : 0;
    seeds = malloc(sizeof(double) * EMPC_NX * (size_t)(n_seeds + 1));
    if (seeds == NULL || fread(lb, sizeof lb, 1, fh) != 1 || fread(ub, sizeof ub, 1, fh) != 1
        || fread(u_lb, sizeof u_lb, 1, fh) != 1 || fread(u_ub, sizeof u_ub, 1, fh) != 1
        || fread(seeds, sizeof(double) * EMPC_NX, (size_t)n_seeds, fh) != (size_t)n_seeds) {
        fclose(fh);
        return 0;
    }
    fclose(fh);
    return 1;
}

int main(int argc, char **argv)
{
    struct search searches[] = {
        {"evaluate", empc_evaluate, {0, 0, 0, 0, 0}, 0},
#if EMPC_HAS_BST
        {"bst", empc_evaluate_tree, {0, 0, 0, 0, 0}, 0},
#endif
#if EMPC_HAS_ACTIVE_SET
        {"activeset", empc_evaluate_active_set, {0, 0, 0, 0, 0}, 0},
#endif
#if EMPC_HAS_SEQUENTIAL
        {"sequential", empc_evaluate_sequential, {0, 0, 0, 0, 0}, 0},
#endif
    };
    const int n_searches = (int)(sizeof searches / sizeof searches[0]);
    long i, n, failures = 0;
    int k;
    if ((argc != 3 && argc != 4) || !read_seeds(argv[1])) {
        fprintf(stderr, "usage: %s SEEDS N [STREAM] (SEEDS: see the source)\n", argv[0]);
        return 2;
    }
    n = atol(argv[2]);
    rng_state += argc == 4 ? 0x2545F4914F6CDD1DULL * (uint64_t)atol(argv[3]) : 0;
    for (i = 0; i < n; ++i) {
        empc_real x[EMPC_NX];
        draw(i, x);
        for (k = 0; k < n_searches; ++k) {
            check(&searches[k], x);
        }
    }
    for (k = 0; k < n_searches; ++k) {
        const struct search *s = &searches[k];
        printf("%s samples %ld inside %ld certified_outside %ld outside %ld nonfinite %ld "
               "uncertified %ld failures %ld\n", s->name, n, s->counts[0], s->counts[4],
               s->counts[1], s->counts[2], s->counts[3], s->failures);
        failures += s->failures;
    }
    free(seeds);
    return failures != 0;
}
