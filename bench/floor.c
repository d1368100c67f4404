/*
 * The floor of the engine benchmark: the closed loop of ref_kernel.c (the collapsed law
 * (33)-(34) against a CARMA cascade (1)-(2), plain C loops) run as a program of its own,
 * compiled by bench_engine.py with gcc -O3 -march=native. No Python and no ctypes: it
 * reads its inputs once from a file, runs the whole simulation `repeats` times, and
 * prints the best wall time of one simulation and the sum of its SAE values (which the
 * benchmark compares with the engine's).
 *
 * Usage: floor INPUT REPEATS
 * INPUT (native byte order): 14 int64 E S T K P EA na nb N L pmax q Ed store, then the
 * float64/int64 arrays of ref_run in its argument order: A B n m erow rows last width
 * coef U yr yr_ext d.
 */
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

#include "ref_kernel.c"

static void *take(FILE *f, size_t count, size_t size)
{
    void *p = malloc(count * size + 1);
    if (!p || fread(p, size, count, f) != count) { fprintf(stderr, "short input\n"); exit(2); }
    return p;
}

static double now(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return ts.tv_sec + 1e-9 * ts.tv_nsec;
}

int main(int argc, char **argv)
{
    if (argc != 3) { fprintf(stderr, "usage: floor INPUT REPEATS\n"); return 2; }
    FILE *f = fopen(argv[1], "rb");
    if (!f) { perror(argv[1]); return 2; }
    long *h = take(f, 14, sizeof(long));
    int E = h[0], S = h[1], T = h[2], K = h[3], P = h[4], EA = h[5], na = h[6], nb = h[7];
    int N = h[8], L = h[9], pmax = h[10], q = h[11], Ed = h[12], store = h[13];
    double *A = take(f, (size_t)EA * S * (na + 1), 8), *B = take(f, (size_t)EA * S * (nb + 1), 8);
    long *n = take(f, S, 8), *m = take(f, S, 8);
    double *erow = take(f, N, 8);
    long *rows = take(f, L, 8), *last = take(f, L, 8), *width = take(f, L, 8);
    double *coef = take(f, (size_t)L * pmax, 8), *U = take(f, q, 8);
    double *yr = take(f, T + 1, 8), *yr_ext = take(f, T + 1 + N, 8);
    double *d = take(f, (size_t)Ed * S * K * (T + 1), 8);
    fclose(f);
    double *y_out = store ? malloc((size_t)E * (S + 1) * K * (T + 1) * 8) : NULL;
    double *sae = malloc((size_t)E * K * 8);
    long *status = malloc((size_t)E * 3 * 8);
    int repeats = atoi(argv[2]);
    double best = 1e300;
    for (int r = 0; r < repeats; r++) {
        double t0 = now();
        if (ref_run(E, S, T, K, P, EA, na, nb, A, B, n, m, N, L, pmax, q, erow, rows, last,
                    width, coef, U, yr, yr_ext, Ed, d, y_out, sae, status, 1e100) != 0)
            return 3;
        double t1 = now();
        if (t1 - t0 < best) best = t1 - t0;
    }
    double total = 0.0;
    for (size_t i = 0; i < (size_t)E * K; i++) total += sae[i];
    printf("%.9e %.17e\n", best, total);
    return 0;
}
