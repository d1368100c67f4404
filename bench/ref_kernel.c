/*
 * Reference kernel of the benchmark: the closed loop of the collapsed law (33)-(34)
 * against a CARMA cascade (1)-(2), written as a plain C loop, independently of the
 * library's numba kernel. It is what "the hardware limit" means in bench_engine.py:
 * the same arithmetic, compiled by gcc -O3 -march=native, no Python in the loop.
 *
 * Signals are kept as rows (y_0 .. y_{S-1}, u) of two padded buffers, the batch being
 * run and the previous one (swapped, not copied, at a batch's end); `pad` zeros
 * precede t = 0. Per sample t: y_i(t) of the strictly proper stages S-2 .. 0 from
 * A_i y_i = B_i y_{i+1} + d_i; then
 *     v = sum_l E[l] (y_r(t+1+l) - y0(min(t+1+l, T), k-1))
 *       + sum_i sum_l Y_i[l] Δk y_i(t + o_i - p_i + 1 + l)
 *       + sum_l U[l] ΔkΔt u(t - q + l),
 *     u(t) = u(t-1,k) + u(t,k-1) - u(t-1,k-1) + v;
 * then the innermost stage responds to u(t). A member stops at the first signal
 * outside (-limit, limit). sae[e*K + k] gets sum_{t=1..T} |y_r(t) - y0(t)|.
 *
 * Arrays (row-major): A[EA][S][na+1], B[EA][S][nb+1] (EA = 1: one plant for every
 * member, else E), n[S], m[S]; law: E_row[N], rows[L], last[L], width[L],
 * coef[L][pmax], U[q]; yr[T+1], yr_ext[T+1+N]; d[Ed][S][K][T+1] (Ed = 1 or E);
 * y_out[E][S+1][K][T+1] or NULL (then only the SAE is kept); sae[E][K];
 * status[E][3] = (code, k, t), code 1 when the member diverged.
 */
#include <math.h>
#include <stdlib.h>
#include <string.h>

int ref_run(int E, int S, int T, int K, int P,
            int EA, int na, int nb, const double *A, const double *B,
            const long *n, const long *m,
            int N, int L, int pmax, int q,
            const double *erow, const long *rows, const long *last, const long *width,
            const double *coef, const double *U,
            const double *yr, const double *yr_ext,
            int Ed, const double *d,
            double *y_out, double *sae, long *status, double limit)
{
    const int W = P + T + 1;            /* length of a padded signal row */
    const size_t rowlen = (size_t)(S + 1) * W;
    double *buf = calloc(2 * rowlen, sizeof(double));
    double *err = malloc((size_t)(T + 1 + N) * sizeof(double));
    if (!buf || !err) { free(buf); free(err); return -1; }

    for (int e = 0; e < E; e++) {
        const double *Ae = A + (size_t)(EA > 1 ? e : 0) * S * (na + 1);
        const double *Be = B + (size_t)(EA > 1 ? e : 0) * S * (nb + 1);
        const double *de = d + (size_t)(Ed > 1 ? e : 0) * S * K * (T + 1);
        double *cur = buf, *prev = buf + rowlen;
        memset(buf, 0, 2 * rowlen * sizeof(double));
        status[3 * e] = 0;
        for (int k = 0; k < K; k++) {
            memset(cur, 0, rowlen * sizeof(double));
            for (int j = 0; j < T + 1 + N; j++)
                err[j] = yr_ext[j] - prev[P + (j < T ? j : T)];
            double acc = 0.0;
            int code = 0, stop = T;
            for (int t = 0; t <= T; t++) {
                const int c = P + t;
                int bad = 0;
                for (int i = S - 2; i >= 0; i--) {            /* (1), innermost first */
                    const double *a = Ae + i * (na + 1), *b = Be + i * (nb + 1);
                    double *yi = cur + (size_t)i * W, *xi = cur + (size_t)(i + 1) * W;
                    double sa = 0.0, sb = 0.0;
                    for (int j = 1; j <= n[i]; j++) sa += a[j] * yi[c - j];
                    for (int j = 0; j <= m[i]; j++) sb += b[j] * xi[c - j];
                    yi[c] = -sa + sb + de[((size_t)i * K + k) * (T + 1) + t];
                    if (!(fabs(yi[c]) < limit)) bad = 1;
                }
                if (bad) { code = 1; stop = t; break; }
                double v = 0.0;                                /* the collapsed law */
                for (int j = 0; j < N; j++) v += erow[j] * err[t + 1 + j];
                for (int i = 0; i < L; i++) {
                    const double *cr = cur + rows[i] * W, *pr = prev + rows[i] * W;
                    const int s0 = c + (int)last[i] - (int)width[i] + 1;
                    for (int j = 0; j < width[i]; j++)
                        v += coef[i * pmax + j] * (cr[s0 + j] - pr[s0 + j]);
                }
                double *cu = cur + (size_t)S * W, *pu = prev + (size_t)S * W;
                for (int j = 0; j < q; j++) {
                    const int s = c - q + j;
                    v += U[j] * ((cu[s] - pu[s]) - (cu[s - 1] - pu[s - 1]));
                }
                const double u = cu[c - 1] + pu[c] - pu[c - 1] + v;   /* (34) */
                cu[c] = u;
                {                                              /* (2) */
                    const int i = S - 1;
                    const double *a = Ae + i * (na + 1), *b = Be + i * (nb + 1);
                    double *yi = cur + (size_t)i * W;
                    double sa = 0.0, sb = 0.0;
                    for (int j = 1; j <= n[i]; j++) sa += a[j] * yi[c - j];
                    for (int j = 0; j <= m[i]; j++) sb += b[j] * cu[c - j];
                    yi[c] = -sa + sb + de[((size_t)i * K + k) * (T + 1) + t];
                    if (!(fabs(u) < limit && fabs(yi[c]) < limit)) { code = 1; stop = t; break; }
                }
                if (t > 0) acc += fabs(yr[t] - cur[c]);
            }
            if (y_out) {
                for (int r = 0; r <= S; r++)
                    memcpy(y_out + (((size_t)e * (S + 1) + r) * K + k) * (T + 1),
                           cur + (size_t)r * W + P, (size_t)(stop + 1) * sizeof(double));
            }
            if (code) {
                status[3 * e] = code; status[3 * e + 1] = k; status[3 * e + 2] = stop;
                for (int kk = k; kk < K; kk++) sae[(size_t)e * K + kk] = INFINITY;
                break;
            }
            sae[(size_t)e * K + k] = acc;
            double *tmp = prev; prev = cur; cur = tmp;       /* the batch becomes memory */
        }
    }
    free(buf);
    free(err);
    return 0;
}
