/* symslide compiled plant: Lemke's method with lexicographic pivoting and the verified retries.
 *
 * A line-by-line port of symslide/sim/lcp.py (lemke, _lexmin, _result, solve_lcp): the same
 * tableau, the same pivot arithmetic in the same order (no FMA: the build uses
 * -ffp-contract=off), the same ratio test with its tie tolerance, the same lexicographic rule
 * (first row of the lexicographic minimum, as numpy's stable lexsort) and the same retries over
 * SS_TIE_TOLERANCES with the same verification. Only w = M z + q is summed in a different order
 * than numpy's BLAS (round-off).
 *
 * Fixed-size stack buffers: n <= SS_NMAX. No allocation.
 * Expects from the generated configuration: SS_NMAX, SS_NTIES, ss_tie_tolerances[],
 * SS_PIVOT_TOL, SS_LCP_TOLERANCE, SS_LEMKE_ITER_FACTOR.
 */

/* Outcome codes of one Lemke attempt (mirrored in compiled_plant.py). */
#define SS_OK 0
#define SS_RAY 1          /* "lemke: ray termination (no solution reachable from this start)" */
#define SS_ITER_LIMIT 2   /* "lemke: iteration limit reached" */
#define SS_NONFINITE 3    /* "lemke: non-finite problem data" */
#define SS_UNVERIFIED 4   /* "residual ..., min w ..." */

/* One attempt as recorded for the error report: code, residual, min w, iteration, entering. */
#define SS_ATT_FIELDS 5

static double ss_complementarity_residual(int n, const double *z, const double *w) {
  double r = 0.0;
  for (int i = 0; i < n; ++i) {
    double m = z[i] < w[i] ? z[i] : w[i];
    double a = fabs(m);
    if (a > r || a != a) r = a;
  }
  return r;
}

/* LU with partial pivoting of a (n x n, row-major, in place). Returns 0 when singular. */
static int ss_lu(int n, double *a, int *piv) {
  for (int c = 0; c < n; ++c) {
    int p = c;
    double best = fabs(a[c * n + c]);
    for (int r = c + 1; r < n; ++r) { double v = fabs(a[r * n + c]); if (v > best) { best = v; p = r; } }
    piv[c] = p;
    if (!(best > 0.0)) return 0;
    if (p != c) for (int j = 0; j < n; ++j) { double t = a[c * n + j]; a[c * n + j] = a[p * n + j]; a[p * n + j] = t; }
    const double d = a[c * n + c];
    for (int r = c + 1; r < n; ++r) {
      const double f = a[r * n + c] / d;
      a[r * n + c] = f;
      if (f == 0.0) continue;
      for (int j = c + 1; j < n; ++j) a[r * n + j] -= f * a[c * n + j];
    }
  }
  return 1;
}

/* The LU of small bases (m <= SS_MP), rows padded to SS_MP columns (zero beyond m) so that the
 * row updates are vector operations. Element by element the same pivots and the same
 * operations as ss_lu (and ss_lu_solve), L packed below the diagonal the same way: row r's
 * entries j > c get a[r][j] -= f a[c][j]; the columns j <= c subtract f times zero (the
 * pivot row is copied with those lanes cleared), which changes nothing. */
#define SS_MP 16
/* four doubles (GCC/clang vector extension: element-wise IEEE operations, two SSE2 halves on
 * the baseline instruction set); the padded arrays are 64-byte aligned */
typedef double ss_v4 __attribute__((vector_size(32)));
typedef long long ss_m4 __attribute__((vector_size(32)));
#define SS_V4(p) ((ss_v4 *)__builtin_assume_aligned((p), 32))
SS_INLINE ss_v4 ss_loadu(const double *p) { ss_v4 v; __builtin_memcpy(&v, p, sizeof v); return v; }
SS_INLINE void ss_storeu(double *p, ss_v4 v) { __builtin_memcpy(p, &v, sizeof v); }
static const ss_m4 ss_keep_after[4] = {{0, -1, -1, -1}, {0, 0, -1, -1}, {0, 0, 0, -1}, {0, 0, 0, 0}};
/* The elimination of ss_lu_padw and ss_gauss_padw, rows padded to LD columns (LD = 8 or 16, a
 * compile-time constant: the row updates are LD / 4 vector operations): partial pivoting on the
 * first m columns, row swaps over the first nc columns (m; m + 1 with a right-hand side), the
 * pivots recorded in piv unless it is null (a constant where it is inlined). */
SS_INLINE int ss_elim_padw(int m, int nc, double *restrict a, int *restrict piv, const int LD) {
  const int nq = (nc + 3) / 4;
  for (int c = 0; c < m; ++c) {
    int p = c;
    double best = fabs(a[c * LD + c]);
    for (int r = c + 1; r < m; ++r) {  /* (branch-free: the first largest, as ss_lu) */
      const double v = fabs(a[r * LD + c]);
      const int gt = v > best;
      p = gt ? r : p;
      best = gt ? v : best;
    }
    if (piv) piv[c] = p;
    if (!(best > 0.0)) return 0;
    if (p != c) {
      ss_v4 *vc = SS_V4(a + c * LD), *vp = SS_V4(a + p * LD);
      for (int q = 0; q < nq; ++q) { const ss_v4 t = vc[q]; vc[q] = vp[q]; vp[q] = t; }
    }
    const ss_v4 *vc = SS_V4(a + c * LD);
    const int q0 = c / 4;
    ss_v4 prow[SS_MP / 4];
    for (int q = 0; q < LD / 4; ++q)
      prow[q] = (ss_v4)((ss_m4)vc[q] & (q < q0 ? ss_keep_after[3] : q == q0 ? ss_keep_after[c % 4] : ~ss_keep_after[3]));
    const double d = a[c * LD + c];
    for (int r = c + 1; r < m; ++r) {
      double *ar = a + r * LD;
      const double f = ar[c] / d;
      if (f != 0.0) {
        ss_v4 *vr = SS_V4(ar);
        for (int q = 0; q < LD / 4; ++q) vr[q] -= f * prow[q];
      }
      ar[c] = f;
    }
  }
  return 1;
}

/* ss_lu_padw: the LU, rows padded to LD columns; ss_lu_pad: LD = SS_MP. */
SS_INLINE int ss_lu_padw(int m, double *restrict a, int *restrict piv, const int LD) {
  return ss_elim_padw(m, m, a, piv, LD);
}

SS_INLINE void ss_lu_padw_solve(int m, const double *restrict lu, const int *restrict piv,
                                double *restrict bx, const int LD) {
  for (int c = 0; c < m; ++c) { int p = piv[c]; if (p != c) { double t = bx[c]; bx[c] = bx[p]; bx[p] = t; } }
  for (int r = 1; r < m; ++r) { double s = bx[r]; for (int j = 0; j < r; ++j) s -= lu[r * LD + j] * bx[j]; bx[r] = s; }
  for (int r = m - 1; r >= 0; --r) {
    double s = bx[r];
    for (int j = r + 1; j < m; ++j) s -= lu[r * LD + j] * bx[j];
    bx[r] = s / lu[r * LD + r];
  }
}

/* ss_lu_padw and ss_lu_padw_solve in one pass for one right-hand side, carried in column m of
 * the padded rows (m < LD): the elimination updates it as the forward substitution would (the
 * same operations in the same order: row r's entry minus its factors times the pivot rows'
 * entries, the row swaps applied as they happen), then back substitution into y. Returns 0
 * when singular (an exact zero pivot); the U diagonal is left in a for the caller's checks,
 * which must come before ss_back_padw. */
SS_INLINE int ss_gauss_padw(int m, double *restrict a, const int LD) {
  return ss_elim_padw(m, m + 1, a, 0, LD);  /* the columns of the matrix and the right-hand side */
}

SS_INLINE void ss_back_padw(int m, const double *restrict a, double *restrict y, const int LD) {
  for (int r = m - 1; r >= 0; --r) {
    double s = a[r * LD + m];
    for (int j = r + 1; j < m; ++j) s -= a[r * LD + j] * y[j];
    y[r] = s / a[r * LD + r];
  }
}

/* Solve with ss_lu's factors (leading dimension n): the same operations as ss_lu_padw_solve. */
static void ss_lu_solve(int n, const double *lu, const int *piv, double *bx) { ss_lu_padw_solve(n, lu, piv, bx, n); }

SS_INLINE int ss_lu_pad(int m, double *restrict a, int *restrict piv) { return ss_lu_padw(m, a, piv, SS_MP); }
SS_INLINE void ss_lu_pad_solve(int m, const double *restrict lu, const int *restrict piv, double *restrict bx) {
  ss_lu_padw_solve(m, lu, piv, bx, SS_MP);
}

/* Lemke's tableau is kept condensed: only the n + 1 nonbasic columns (variables 0..n-1 are w,
 * n..2n-1 z, 2n the artificial z0), each row padded to SS_NCP. The full tableau of lcp.lemke
 * holds a basic variable's column as an exact unit vector, and pivoting keeps it exact (the
 * pivot row divided by the pivot gives 0 / p = 0 and 1 there, the other rows subtract f 0 = 0
 * or f 1 = f from f): the condensed tableau leaves them out and is otherwise the same numbers.
 * A pivot puts the leaving variable's unit column in place of the entering one's and then
 * performs numpy's ``pivot`` on the condensed rows, element by element the same operations
 * (the pivot row divided by the pivot, every other row minus its factor times the pivot row;
 * rows with a zero factor are skipped: x - 0 * y == x): bit for bit the full tableau's values.
 * The pivot row is copied out first so that the row updates vectorize (no aliasing). Compiled
 * for the baseline instruction set and for AVX2 (the same IEEE operations: bit-identical). */
#define SS_NCP (((SS_NMAX + 1) + 3) / 4 * 4)
#define SS_PIVOT_BODY                                                                         \
  {                                                                                           \
    double prow[SS_NCP], factor[SS_NMAX];                                                     \
    double *pr = A + row * SS_NCP;                                                            \
    const double p = pr[pc];                                                                  \
    for (int i = 0; i < n; ++i) { factor[i] = i == row ? 0.0 : A[i * SS_NCP + pc]; A[i * SS_NCP + pc] = 0.0; } \
    pr[pc] = 1.0;                                                                             \
    for (int j = 0; j < ncp; ++j) { pr[j] /= p; prow[j] = pr[j]; }                            \
    b[row] /= p;                                                                              \
    const double brow = b[row];                                                               \
    for (int i = 0; i < n; ++i) {                                                             \
      const double f = factor[i];                                                             \
      if (f == 0.0) continue;                                                                 \
      double *restrict ri = A + i * SS_NCP;                                                   \
      for (int j = 0; j < ncp; ++j) ri[j] -= f * prow[j];                                     \
      b[i] -= f * brow;                                                                       \
    }                                                                                         \
  }
#define SS_PIVOT_ARGS double *restrict A, double *restrict b, int n, int ncp, int row, int pc
static __attribute__((noinline)) void ss_pivot_default(SS_PIVOT_ARGS) SS_PIVOT_BODY
#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
static __attribute__((noinline, target("avx2"))) void ss_pivot_avx2(SS_PIVOT_ARGS) SS_PIVOT_BODY
#define SS_PIVOT_ISA(avx2, ...) ((avx2) ? ss_pivot_avx2(__VA_ARGS__) : ss_pivot_default(__VA_ARGS__))
#else
#define SS_PIVOT_ISA(avx2, ...) ss_pivot_default(__VA_ARGS__)
#endif

/* Element (r, v) of the full tableau: variable v's column, condensed or a unit vector. */
static inline double ss_tab(const double *A, const int *varpos, const int *basis, int r, int v) {
  return varpos[v] >= 0 ? A[r * SS_NCP + varpos[v]] : (basis[r] == v ? 1.0 : 0.0);
}

/* Row among rows[0..m) whose [b, B^-1] / col is lexicographically smallest (the first such);
 * B^-1 is the full tableau's first n columns (the w variables'). */
static int ss_lexmin(int n, const int *rows, int m, const double *col, const double *b,
                     const double *A, const int *varpos, const int *basis) {
  int best = rows[0];
  for (int t = 1; t < m; ++t) {
    int r = rows[t];
    double cr = col[r], cb = col[best];
    int smaller = 0;
    double kr = b[r] / cr, kb = b[best] / cb;
    if (kr < kb) smaller = 1;
    else if (kr == kb) {
      for (int j = 0; j < n; ++j) {
        kr = ss_tab(A, varpos, basis, r, j) / cr;
        kb = ss_tab(A, varpos, basis, best, j) / cb;
        if (kr < kb) { smaller = 1; break; }
        if (kr > kb) break;
      }
    }
    if (smaller) best = r;
  }
  return best;
}

/* max |x_i| over n entries, NaN when one is not finite (one pass, four independent lanes). */
static double ss_m_abs(int n, const double *x) {
  double m[4] = {0.0, 0.0, 0.0, 0.0};
  int bad = 0, i = 0;
  for (; i + 4 <= n; i += 4)
    for (int l = 0; l < 4; ++l) {
      const double a = fabs(x[i + l]);
      m[l] = a > m[l] ? a : m[l];
      bad |= !(a <= 1.7976931348623157e308);
    }
  for (; i < n; ++i) { const double a = fabs(x[i]); m[0] = a > m[0] ? a : m[0]; bad |= !(a <= 1.7976931348623157e308); }
  const double r = (m[0] > m[1] ? m[0] : m[1]) > (m[2] > m[3] ? m[2] : m[3]) ? (m[0] > m[1] ? m[0] : m[1]) : (m[2] > m[3] ? m[2] : m[3]);
  return bad ? NAN : r;
}

/* Lemke's method on (M, q), M row-major n x n. On success z, w, *iters and zbasic (1 where z_i
 * is basic in the final complementary basis) are set and SS_OK returned; otherwise the failure
 * code, with the iteration and entering variable in att. */
static int ss_lemke(int n, const double *M, const double *q, double mabs, double tie_tol,
                    long max_iterations, double *z, double *w, long *iters, int *zbasic, double *att,
                    long *pivots, int avx2) {
  double A[SS_NMAX * SS_NCP] __attribute__((aligned(64)));
  double b[SS_NMAX], colv[SS_NMAX];
  int basis[SS_NMAX], rows[SS_NMAX], varpos[2 * SS_NMAX + 1];
  const int ncp = (n + 1 + 3) / 4 * 4;  /* condensed columns, padded (zero beyond n + 1) */
  int i, j;
  /* mabs: max |M| (NaN when an entry is not finite), from ss_m_abs */
  for (i = 0; i < n; ++i) if (!isfinite(q[i])) { att[0] = SS_NONFINITE; return SS_NONFINITE; }
  if (!(mabs < INFINITY)) { att[0] = SS_NONFINITE; return SS_NONFINITE; }
  int all_nonneg = 1;
  for (i = 0; i < n; ++i) if (!(q[i] >= 0)) { all_nonneg = 0; break; }
  if (n == 0 || all_nonneg) {
    for (i = 0; i < n; ++i) { z[i] = 0.0; w[i] = q[i]; zbasic[i] = 0; }
    *iters = 0;
    return SS_OK;
  }
  if (max_iterations <= 0) max_iterations = SS_LEMKE_ITER_FACTOR * (n + 1);
  /* Tableau [I, -M, -1], x_B = b - A[:, j] x_j; basis w. Condensed: the columns of z (-M) and
   * z0 (-1). The scale is the full tableau's largest entry (the identity's 1 at least). */
  double scale = 1.0, amax = mabs > 1.0 ? mabs : 1.0;
  for (i = 0; i < n; ++i) {
    double *row = A + i * SS_NCP;
    for (j = 0; j < n; ++j) row[j] = -M[i * n + j];
    row[n] = -1.0;
    for (j = n + 1; j < ncp; ++j) row[j] = 0.0;
    b[i] = q[i];
    basis[i] = i;
    varpos[i] = -1;
    varpos[n + i] = i;
  }
  varpos[2 * n] = n;
  if (amax > scale) scale = amax;

#define SS_PIVOT(ROW, VAR)                                                       \
  do {                                                                           \
    const int pc_ = varpos[VAR], leave_ = basis[ROW];                            \
    SS_PIVOT_ISA(avx2, A, b, n, ncp, ROW, pc_);                                  \
    varpos[leave_] = pc_; varpos[VAR] = -1; basis[ROW] = (VAR); ++*pivots;       \
  } while (0)

  /* First pivot: z0 enters at the row of the most negative q (lexicographic ties). */
  double qmin = q[0];
  for (i = 1; i < n; ++i) if (q[i] < qmin) qmin = q[i];
  double thr = qmin + tie_tol * (fabs(qmin) > 1.0 ? fabs(qmin) : 1.0);
  int m = 0;
  for (i = 0; i < n; ++i) if (q[i] <= thr) rows[m++] = i;
  for (i = 0; i < n; ++i) colv[i] = 1.0;
  int row = m == 1 ? rows[0] : ss_lexmin(n, rows, m, colv, b, A, varpos, basis);
  SS_PIVOT(row, 2 * n);
  int entering = n + row;
  for (long it = 1; it <= max_iterations; ++it) {
    const int ec = varpos[entering];
    for (i = 0; i < n; ++i) colv[i] = A[i * SS_NCP + ec];
    const double lim = SS_PIVOT_TOL * scale;
    m = 0;
    for (i = 0; i < n; ++i) if (colv[i] > lim) rows[m++] = i;
    if (m == 0) {
      att[0] = SS_RAY; att[3] = (double)it; att[4] = (double)entering;
      return SS_RAY;
    }
    double rmin = b[rows[0]] / colv[rows[0]];
    for (int t = 1; t < m; ++t) { double r = b[rows[t]] / colv[rows[t]]; if (r < rmin) rmin = r; }
    thr = rmin + tie_tol * (fabs(rmin) > 1.0 ? fabs(rmin) : 1.0);
    int nb = 0;
    for (int t = 0; t < m; ++t) if (b[rows[t]] / colv[rows[t]] <= thr) rows[nb++] = rows[t];
    row = -1;
    for (int t = 0; t < nb; ++t) if (basis[rows[t]] == 2 * n) { row = rows[t]; break; }
    if (row < 0) row = nb == 1 ? rows[0] : ss_lexmin(n, rows, nb, colv, b, A, varpos, basis);
    int leaving = basis[row];
    SS_PIVOT(row, entering);
    if (leaving == 2 * n) {
      /* lcp._result: solve the final basis' linear system afresh (w - M z = q over the basic
       * columns), so the solution carries no tableau round-off; the tableau's if singular.
       * The basis is complementary (w_i or z_i basic for each i), so the system splits: the
       * rows of the basic z give M_ZZ z_Z = -q_Z (the rest only sets the basic w, which is
       * not needed: w = M z + q below). That p x p system is solved (p is about a third of
       * n); the full n x n one only if the basis were not complementary. */
      double xv[2 * SS_NMAX + 1], xb[SS_NMAX];
      int piv[SS_NMAX], Zl[SS_NMAX], p = 0, complementary = 1;
      for (i = 0; i < n; ++i) {
        const int zi = varpos[n + i] < 0, wi = varpos[i] < 0;
        complementary &= zi != wi;
        Zl[p] = i; p += zi;
      }
      for (j = 0; j < 2 * n + 1; ++j) xv[j] = 0.0;
      if (complementary && p < SS_MP) {  /* (the right-hand side in column p) */
        double Mzz[SS_MP * SS_MP] __attribute__((aligned(64))), y[SS_MP];
        for (int a = 0; a < p; ++a) {
          for (int c = 0; c < p; ++c) Mzz[a * SS_MP + c] = M[Zl[a] * n + Zl[c]];
          Mzz[a * SS_MP + p] = -q[Zl[a]];
          for (int c = p + 1; c < SS_MP; ++c) Mzz[a * SS_MP + c] = 0.0;
        }
        if (p == 0 || ss_gauss_padw(p, Mzz, SS_MP)) {
          ss_back_padw(p, Mzz, y, SS_MP);
          for (int a = 0; a < p; ++a) xv[n + Zl[a]] = y[a];
        } else {
          for (i = 0; i < n; ++i) xv[basis[i]] = b[i];
        }
      } else {
        double Cb[SS_NMAX * SS_NMAX];
        for (i = 0; i < n; ++i)
          for (j = 0; j < n; ++j) {
            const int v = basis[j];
            Cb[i * n + j] = v < n ? (i == v ? 1.0 : 0.0) : -M[i * n + (v - n)];
          }
        for (i = 0; i < n; ++i) xb[i] = q[i];
        if (ss_lu(n, Cb, piv)) ss_lu_solve(n, Cb, piv, xb);
        else for (i = 0; i < n; ++i) xb[i] = b[i];
        for (i = 0; i < n; ++i) xv[basis[i]] = xb[i];
      }
      for (i = 0; i < n; ++i) { double v = xv[n + i]; z[i] = v > 0.0 ? v : (v != v ? v : 0.0); }
      int nzj[SS_NMAX], nnz = 0;  /* w = M z + q over the nonzero z (zeros add exact zeros) */
      for (j = 0; j < n; ++j) { nzj[nnz] = j; nnz += z[j] != 0.0; }
      for (i = 0; i < n; ++i) {
        double s = 0.0;
        for (int t = 0; t < nnz; ++t) s += M[i * n + nzj[t]] * z[nzj[t]];
        w[i] = s + q[i];
      }
      for (i = 0; i < n; ++i) zbasic[i] = 0;
      for (i = 0; i < n; ++i) if (basis[i] >= n && basis[i] < 2 * n) zbasic[basis[i] - n] = 1;
      *iters = it;
      return SS_OK;
    }
    entering = leaving < n ? leaving + n : leaving - n;
  }
#undef SS_PIVOT
  att[0] = SS_ITER_LIMIT;
  return SS_ITER_LIMIT;
}

/* solve_lcp: Lemke over the tie tolerances until a solution verifies. att: SS_NTIES rows of
 * SS_ATT_FIELDS. Returns 0 on success (with the attempt index in *which), 1 on failure. */
static __attribute__((noinline)) int ss_solve_lcp(int n, const double *M, const double *q,
                                                  long max_iterations, double *z, double *w,
                                                  double *residual, long *iters, int *zbasic,
                                                  double *att, int *which, long *pivots, int avx2) {
  double scale = 1.0;
  for (int i = 0; i < n; ++i) { double a = fabs(q[i]); if (a > scale) scale = a; }
  for (int t = 0; t < SS_NTIES * SS_ATT_FIELDS; ++t) att[t] = 0.0;
  const double mmax = ss_m_abs(n * n, M);
  for (int t = 0; t < SS_NTIES; ++t) {
    double *a = att + t * SS_ATT_FIELDS;
    int code = ss_lemke(n, M, q, mmax, ss_tie_tolerances[t], max_iterations, z, w, iters, zbasic, a, pivots, avx2);
    if (code != SS_OK) continue;
    double res = ss_complementarity_residual(n, z, w);
    /* Round-off in w = M z + q grows with |M| |z|: the residual is judged against that scale. */
    double zmax = 0.0;
    for (int i = 0; i < n; ++i) if (z[i] > zmax) zmax = z[i];
    const double scale_z = scale > mmax * zmax ? scale : mmax * zmax;
    int ok = res <= SS_LCP_TOLERANCE * scale_z;
    double minw = INFINITY;
    for (int i = 0; i < n; ++i) {
      if (!(w[i] >= -SS_LCP_TOLERANCE * scale_z)) ok = 0;
      if (w[i] < minw) minw = w[i];
    }
    if (ok) { *residual = res; *which = t; return 0; }
    a[0] = SS_UNVERIFIED; a[1] = res; a[2] = minw;
  }
  return 1;
}
