/* J, predictions, gradients and exact condensed Hessians of S attack scenarios in one call
   (solvers/drmpc/sqp.py, ScenarioModel; its numpy/CasADi path is the reference).  The RK4 step
   and its derivatives are the CasADi-generated drmpc_step0/1/2 prepended to this file (same SX
   expressions as the reference); only the recursions are written here.

   Sizes are #defines set by sqp.py before this file: NX, NU (the robot model's state and input
   dimensions), K4 = NX K (the neighbours' part of x_N), NP (model parameters per step),
   DRMPC_NW / NARG / NRES (the generated functions' work vectors).  NZ = NX + NU.
   Layouts (C order): s [NU N]; A [S, NU N]; x0 [NX]; nb [N+1, K4]; par [N, NP]; P, P2 = P + P^T
   [NX, NX]; Q [n, n]; Rs, Ra [NU, NU]; L0 [NZ, NZ].  Outputs: J [S]; X [S, N+1, NX]; (order >= 1)
   dJds, dJda [S, NU N]; (order 2) H [S, NU N, NU N], or with weights mu the Lagrangian Hessian
   H [NU N, NU N] (the SQP's H_mu; work then holds NU N x NU N more).  Generated blocks are column-major: A_k
   [NX, NX], B_k [NX, NU], D_k [NZ^2, NX] (column c = vec of Hess F_c).
   The arguments are one struct, mirrored in sqp.py by a ctypes.Structure (EvalArgs). */

#define NZ (NX + NU)
#define NN (NX + K4)

typedef struct {
    long long S, N, order;
    const double *s, *A, *x0, *nb, *par;
    double beta;
    const double *P, *P2, *Q, *Rs, *Ra, *L0;
    double T;
    double *J, *X, *dJds, *dJda, *H, *work;
    long long* iwork;
    const double* mu;   /* order 2: NULL, or scenario weights [S]: H [NU N, NU N] = sum_j mu_j H_j,
                           Hessians only where mu_j > 0 (first order elsewhere) */
} drmpc_args;

/* out[a][j] = sum_b M[a rs + b cs] S[b][j], a, b < NX, j < cols (rows of length m).  Written
   as axpy row updates (no reductions) so that the compiler vectorises them without
   reassociation. */
__attribute__((optimize("O3")))
static void left_nx(double* restrict out, const double* M, long long rs, long long cs, const double* restrict S,
                    long long m, long long cols) {
    long long a, b, j;
    for (a = 0; a < NX; a++) {
        double* oa = out + a * m;
        for (j = 0; j < cols; j++) oa[j] = 0.0;
        for (b = 0; b < NX; b++) {
            const double coef = M[a * rs + b * cs];
            const double* sb = S + b * m;
            for (j = 0; j < cols; j++) oa[j] += coef * sb[j];
        }
    }
}

/* H[i][j] += sum_a S[a][i] LS[a][j] for i < rows, i <= j < cols: the upper triangle only. */
__attribute__((optimize("O3")))
static void upper_add(double* restrict H, const double* restrict S, const double* restrict LS, long long m,
                      long long rows, long long cols) {
    long long a, i, j;
    for (a = 0; a < NX; a++) {
        const double* sa = S + a * m;
        const double* la = LS + a * m;
        for (i = 0; i < rows; i++) {
            const double coef = sa[i];
            double* hi = H + i * m;
            for (j = i; j < cols; j++) hi[j] += coef * la[j];
        }
    }
}

/* O3 for this function only: its row updates vectorise (with alias checks) at -O3, not at the
   -O2 that keeps the generated code's compile time short. */
__attribute__((optimize("O3")))
static void drmpc_condense(long long N, const double* X, const double* nb, const double* Ab, const double* Bb,
                           const double* D, const double* Q, const double* P2, const double* L0, double T,
                           double* lam, double* BtL, double* restrict Hs, double* restrict work, long long second) {
    long long k, a, b, c, i, j, v, w;
    const long long n = NN, m = NU * N;
    /* lambda_N = (P + P^T) x_N; lambda_k = 2T Q_{i.} x_{N_i,k} + A_k^T lambda_{k+1} (lam[k-1] = lambda_k) */
    for (a = 0; a < NX; a++) {
        double acc = 0.0;
        for (b = 0; b < NX; b++) acc += P2[a * NX + b] * X[N * NX + b];
        lam[(N - 1) * NX + a] = acc;
    }
    for (k = N - 1; k >= 1; k--) {
        const double* xk = X + k * NX;
        const double* nk = nb + k * K4;
        const double* l1 = lam + k * NX;
        for (a = 0; a < NX; a++) {
            double acc = 0.0;
            for (b = 0; b < NX; b++) acc += Q[a * n + b] * xk[b];
            for (b = 0; b < K4; b++) acc += Q[a * n + NX + b] * nk[b];
            acc *= 2.0 * T;
            for (c = 0; c < NX; c++) acc += Ab[k * NX * NX + a * NX + c] * l1[c];
            lam[(k - 1) * NX + a] = acc;
        }
    }
    for (k = 0; k < N; k++)
        for (v = 0; v < NU; v++) {
            double acc = 0.0;
            for (c = 0; c < NX; c++) acc += Bb[k * NX * NU + v * NX + c] * lam[k * NX + c];
            BtL[k * NU + v] = acc;
        }
    if (!second) return;
    {
        double* Sk = work;              /* [NX, m] sensitivity of x_k */
        double* Sn = work + NX * m;     /* [NX, m] of x_{k+1} */
        double* LS = work + 2 * NX * m; /* [NX, m] */
        double L[NZ * NZ];
        for (i = 0; i < m * m; i++) Hs[i] = 0.0;
        for (i = 0; i < NX * m; i++) Sk[i] = 0.0;
        for (k = 0; k < N; k++) {
            const double* Dk = D + k * NZ * NZ * NX;
            const double* l1 = lam + k * NX;
            const long long q = NU * k;    /* S_k has nonzero columns 0..q-1 only */
            for (i = 0; i < NZ * NZ; i++) {
                double acc = L0[i];
                for (c = 0; c < NX; c++) acc += l1[c] * Dk[c * NZ * NZ + (i % NZ) * NZ + i / NZ];
                L[i] = acc;
            }
            /* H += S_k^T Lxx S_k + S_k^T Lxv E_k (+ transpose, by the mirroring) + Lvv */
            left_nx(LS, L, NZ, 1, Sk, m, q);
            for (a = 0; a < NX; a++)
                for (v = 0; v < NU; v++) LS[a * m + q + v] = L[a * NZ + NX + v];
            upper_add(Hs, Sk, LS, m, q, q + NU);
            for (v = 0; v < NU; v++)
                for (w = v; w < NU; w++) Hs[(q + v) * m + q + w] += L[(NX + v) * NZ + NX + w];
            /* S_{k+1} = A_k S_k + B_k E_k (A_k column-major) */
            left_nx(Sn, Ab + k * NX * NX, 1, NX, Sk, m, q);
            for (a = 0; a < NX; a++) {
                for (j = q + NU; j < m; j++) Sn[a * m + j] = 0.0;
                for (v = 0; v < NU; v++) Sn[a * m + q + v] = Bb[k * NX * NU + v * NX + a];
            }
            { double* t = Sk; Sk = Sn; Sn = t; }
        }
        /* terminal: S_N^T (P + P^T) S_N */
        left_nx(LS, P2, NX, 1, Sk, m, m);
        upper_add(Hs, Sk, LS, m, m, m);
        for (i = 0; i < m; i++)
            for (j = 0; j < i; j++) Hs[i * m + j] = Hs[j * m + i];
    }
}

static double quad(const double* x, const double* M, long long n) {
    long long a, b;
    double acc = 0.0;
    for (a = 0; a < n; a++) {
        double r = 0.0;
        for (b = 0; b < n; b++) r += M[a * n + b] * x[b];
        acc += x[a] * r;
    }
    return acc;
}

/* sum_d M[c NU + d] u[d]: the first product, then the rest in order (the reference's sum). */
static inline double row_dot(const double* M, long long c, const double* u) {
    long long d;
    double acc = M[c * NU] * u[0];
    for (d = 1; d < NU; d++) acc += M[c * NU + d] * u[d];
    return acc;
}

/* Returns 0, or 1 if a generated function failed. */
int drmpc_eval(const drmpc_args* g) {
    const long long S = g->S, N = g->N, order = g->order, n = NN, m = NU * N;
    const double *s = g->s, *A = g->A, *nb = g->nb, *par = g->par, *Rs = g->Rs, *Ra = g->Ra;
    const double beta = g->beta, T = g->T;
    double* gw = g->work;                            /* generated functions' work vector */
    double* Ab = gw + DRMPC_NW;                      /* [N, NX NX] */
    double* Bb = Ab + N * NX * NX;                   /* [N, NX NU] */
    double* Db = Bb + N * NX * NU;                   /* [N, NZ NZ NX] */
    double* lam = Db + N * NZ * NZ * NX;             /* [N, NX] */
    double* BtL = lam + N * NX;                      /* [N, NU] */
    double* cw = BtL + N * NU;                       /* condensing: 3 NX m */
    double* Hj = cw + 3 * NX * m;                    /* [m, m]: one scenario's Hessian when weighted */
    const int weighted = order == 2 && g->mu != 0;
    double xn[64], v[NU];
    const double* arg[DRMPC_NARG];
    double* res[DRMPC_NRES];
    long long j, k, c;
    if (n > 64) return 1;   /* ScenarioModel falls back before this can happen */
    if (weighted)
        for (k = 0; k < m * m; k++) g->H[k] = 0.0;
    for (j = 0; j < S; j++) {
        const long long ord = weighted && !(g->mu[j] > 0) ? 1 : order;
        const double* a = A + j * m;
        double* x = g->X + j * (N + 1) * NX;
        double Jj = 0.0;
        for (c = 0; c < NX; c++) x[c] = g->x0[c];
        for (k = 0; k < N; k++) {
            const double* xk = x + k * NX;
            int rc;
            for (c = 0; c < NU; c++) v[c] = s[NU * k + c] + beta * a[NU * k + c];
            arg[0] = xk; arg[1] = v; arg[2] = nb + k * K4; arg[3] = nb + (k + 1) * K4; arg[4] = par + k * NP;
            res[0] = x + (k + 1) * NX;
            if (ord == 0) {
                rc = drmpc_step0(arg, res, g->iwork, gw, 0);
            } else {
                res[1] = Ab + k * NX * NX; res[2] = Bb + k * NX * NU;
                if (ord == 1) rc = drmpc_step1(arg, res, g->iwork, gw, 0);
                else { res[3] = Db + k * NZ * NZ * NX; rc = drmpc_step2(arg, res, g->iwork, gw, 0); }
            }
            if (rc) return 1;
            for (c = 0; c < NX; c++) xn[c] = xk[c];
            for (c = 0; c < K4; c++) xn[NX + c] = nb[k * K4 + c];
            Jj += T * (quad(xn, g->Q, n) + quad(s + NU * k, Rs, NU) - beta * quad(a + NU * k, Ra, NU));
        }
        g->J[j] = Jj + quad(x + N * NX, g->P, NX);
        if (ord == 0) continue;
        drmpc_condense(N, x, nb, Ab, Bb, Db, g->Q, g->P2, g->L0, T, lam, BtL,
                       weighted ? Hj : (ord == 2 ? g->H + j * m * m : g->H), cw, ord == 2);
        if (weighted && ord == 2)
            for (k = 0; k < m * m; k++) g->H[k] += g->mu[j] * Hj[k];
        for (k = 0; k < N; k++)
            for (c = 0; c < NU; c++) {
                double rs = row_dot(Rs, c, s + NU * k);
                double ra = row_dot(Ra, c, a + NU * k);
                g->dJds[j * m + NU * k + c] = BtL[NU * k + c] + 2.0 * T * rs;
                g->dJda[j * m + NU * k + c] = beta * BtL[NU * k + c] - 2.0 * T * beta * ra;
            }
    }
    return 0;
}

/* The multi-start projected-gradient ascent of solvers/drmpc/game.py (LocalGame._ascent; its
   numpy loop is the reference), one start after another: each start's iterations are
   independent of the others', so this equals the batched loop.  ev: an S = 1, order 1
   evaluation whose A is the trial buffer and whose J, dJda receive the trial's cost and
   gradient.  U, G [K, NU N] (start-major) and J [K] are the starts, updated in place. */
typedef struct {
    drmpc_args* ev;
    long long K, steps;
    double *U, *J, *G;
    const double* box;
    double min_gain, first_step, grow, tau_min, tau_max, shrink;
    double* d;
} drmpc_ascent_args;

static inline double clip_box(double v, double b) { return v < -b ? -b : (v > b ? b : v); }

int drmpc_ascent(const drmpc_ascent_args* g) {
    drmpc_args* ev = g->ev;
    const long long m = NU * ev->N;
    double* trial = (double*)ev->A;
    double* d = g->d;
    const double* box = g->box;
    long long k, it, i;
    for (k = 0; k < g->K; k++) {
        double* u = g->U + k * m;
        double* gr = g->G + k * m;
        double Jk = g->J[k], step = g->first_step;
        for (i = 0; i < m; i++) trial[i] = clip_box(u[i] + step * gr[i], box[i]);
        for (it = 0; it < g->steps; it++) {
            int moved = 0;
            double Jt;
            for (i = 0; i < m; i++)
                if (trial[i] != u[i]) { moved = 1; break; }
            if (!moved) break;                         /* a KKT point of the box-constrained problem */
            if (drmpc_eval(ev)) return 1;
            Jt = ev->J[0];
            if (Jt > Jk) {
                const double gain = Jt - Jk;
                for (i = 0; i < m; i++) { u[i] = trial[i]; gr[i] = ev->dJda[i]; }
                Jk = Jt;
                if (gain < g->min_gain) break;
                step = g->grow * step < g->first_step ? g->grow * step : g->first_step;
                for (i = 0; i < m; i++) trial[i] = clip_box(u[i] + step * gr[i], box[i]);
            } else {
                /* back to the maximiser of the quadratic fit along the displacement d */
                double slope = 0.0, curv, tau;
                for (i = 0; i < m; i++) { d[i] = trial[i] - u[i]; slope += gr[i] * d[i]; }
                curv = 2.0 * (Jt - Jk - slope);
                if (curv < 0 && slope > 0) {
                    tau = slope / -curv;
                    tau = tau < g->tau_min ? g->tau_min : (tau > g->tau_max ? g->tau_max : tau);
                } else {
                    tau = g->shrink;
                }
                for (i = 0; i < m; i++) trial[i] = u[i] + tau * d[i];
                step *= tau;
            }
        }
        g->J[k] = Jk;
    }
    return 0;
}

/* What this library was built for, checked by sqp.py before any call: 0 NX, 1 NU, 2 K4, 3 NP,
   4 DRMPC_NW, 5 and 6 the sizes of drmpc_args and drmpc_ascent_args; -1 otherwise. */
long long drmpc_sizes(long long which) {
    switch (which) {
        case 0: return NX;
        case 1: return NU;
        case 2: return K4;
        case 3: return NP;
        case 4: return DRMPC_NW;
        case 5: return (long long)sizeof(drmpc_args);
        case 6: return (long long)sizeof(drmpc_ascent_args);
        default: return -1;
    }
}
