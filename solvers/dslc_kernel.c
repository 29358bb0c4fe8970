/* The DSLC / DRHRL learning pass and deployment act in C (solvers/dslc_kernel.py; the numpy
   learner of solvers/dslc.py is the reference).

   Sizes are #defines set by dslc_kernel.py before this file: DSLC_K (neighbour slots K),
   DSLC_B (robots per block), NX and NU (the robot model's state and input dimensions), NPAR
   (model parameters per robot, 2K + 3).  The error model itself is generated from the model's
   CasADi expressions and prepended (dslc_vmodel, or dslc_model robot by robot); nothing here
   depends on the robot beyond NX and NU.  The buffers of a pass are one struct, dslc_ws,
   mirrored in dslc_kernel.py by a ctypes.Structure (Workspace.struct). */
#include <math.h>

#define K DSLC_K
#define NN (NX * (DSLC_K + 1))
#define FF (NN * (NN + 1) / 2)
#define B DSLC_B
#define LANES for (r = 0; r < B; r++)

/* Per-block scratch rows (each B doubles): u_s raw [NU], u_a raw [NU], u_s clipped [NU], u_a
   clipped [NU], g [NX, NU] column-major, critic gradient [n], G [NX], x_N' Q x_N at the current
   step, tanh features [n]. */
#define S_USR 0
#define S_UAR NU
#define S_USC (2 * NU)
#define S_UAC (3 * NU)
#define S_GM (4 * NU)
#define S_GRAD (4 * NU + NX * NU)
#define S_G (S_GRAD + NN)
#define S_Q (S_G + NX)
#define S_TH (S_Q + 1)
#define S_ROWS (S_TH + NN)

/* The buffers of the pass (blocked = [block][row][lane]).  x, xn: step k reads [k & 1] and writes
   the other; phic: phi_c [F] at x_N(t); th: tanh(x) [NX]; nb, mask, par: per-step tables of the
   neighbours [M, K] int64, mask [M, K] and params [M, NPAR] addresses; W_c [F], W_s, W_a [n][NU];
   P [NX NX]; Q [n, n]; mats = [R_s, R_a, R_s^-1, R_a^-1] (NU x NU row-major each); beta [1];
   scal = [T, eta_c, eta_s, eta_a, box_s (NU), box_a (NU)]; scratch [S_ROWS]; xmax [1]: with
   track_bound, max over the predicted states x(t + T) of the window so far of |x_i,c| (INFINITY
   once a NaN was predicted; the retry rule of solvers/dslc.py). */
typedef struct {
    double* x[2];
    double* xn[2];
    double* phic;
    double* th;
    const long long* const* nb;
    const double* const* mask;
    const double* const* par;
    double* Wc;
    double* Ws;
    double* Wa;
    const double* P;
    const double* Q;
    const double* mats;
    const double* beta;
    const double* scal;
    long long attacker, terminal_penalty, n_steps, actor_linear, attacker_linear, track_bound;
    double* scratch;
    double* xmax;
} dslc_ws;

#if defined(__x86_64__) && defined(__has_attribute) && !defined(DSLC_NO_CLONES)
#if __has_attribute(target_clones)
#define DSLC_CLONES __attribute__((target_clones("avx512f", "avx2", "default")))
#endif
#endif
#ifndef DSLC_CLONES
#define DSLC_CLONES
#endif

static inline double clipd(double v, double b) {
    /* np.clip(v, -b, b): NaN propagates (both comparisons false). */
    return v < -b ? -b : (v > b ? b : v);
}

/* One vector holds one quantity of the B robots of a block ("vertical" SIMD): every robot's
   arithmetic is the scalar code's, operation for operation, so the lanes are bit-identical to a
   scalar loop over robots.  GCC lowers the generic vectors to the clone's ISA (SSE2: 4 xmm). */
typedef double vd __attribute__((vector_size(8 * B)));
typedef double vdu __attribute__((vector_size(8 * B), aligned(8), may_alias));
#define LD(p) (*(const vdu*)(p))
#define ST(p, v) (*(vdu*)(p) = (v))

static inline __attribute__((always_inline)) vd bc(double s) {
    vd v;
    int r;
    LANES v[r] = s;
    return v;
}

/* clipd lane by lane as a loop over two local arrays, kept rolled so that the loop vectoriser
   if-converts it into compare + blend; GCC expands comparisons of generic vectors, and the
   fully unrolled loop lane by lane with branches, which defeats the vectoriser. */
#define VCLIP(v, b) ({ double _i[B], _o[B]; const double _b = (b); int _r; ST(_i, (v)); \
    _Pragma("GCC unroll 1") for (_r = 0; _r < B; _r++) _o[_r] = clipd(_i[_r], _b); (vd)LD(_o); })

#ifdef DSLC_MVEC
/* glibc's libmvec sin and cos (within 4 ulp; numpy's SIMD sin and cos also differ from libm's in
   the last bits): declared as SIMD clones, VMAP's lane loop becomes one call per vector. */
__attribute__((simd("notinbranch"))) extern double sin(double);
__attribute__((simd("notinbranch"))) extern double cos(double);
#if defined(__GLIBC__) && (__GLIBC__ > 2 || __GLIBC_MINOR__ >= 35) && !defined(DSLC_NO_MVEC_TANH)
/* libmvec has tanh since glibc 2.35: the policy features are then computed here (libm's scalar
   tanh, ~20 ns, would cost more than numpy's SIMD tanh between two C calls). */
#define DSLC_TANH_IN_C 1
__attribute__((simd("notinbranch"))) extern double tanh(double);
#endif
#endif
#ifndef DSLC_TANH_IN_C
#define DSLC_TANH_IN_C 0
#endif
/* A libm function lane by lane (rolled, like VCLIP, so that the loop vectoriser sees it). */
#define VMAP(fn, v) ({ double _i[B], _o[B]; int _r; ST(_i, (v)); \
    _Pragma("GCC unroll 1") for (_r = 0; _r < B; _r++) _o[_r] = fn(_i[_r]); (vd)LD(_o); })

/* ---------------------------------------------------------------- the generated error model */
DSLC_MODEL_SOURCE

/* x' S x of the lanes: x [n] vectors, S [n, n] shared; the order of the scalar sum
   sum_b (sum_a x_a S_ab) x_b (np.sum((x @ S) * x)). */
static inline __attribute__((always_inline)) vd vquad(const vd* x, const double* S, int n) {
    int a, b;
    vd s = bc(0.0);
    for (b = 0; b < n; b++) {
        vd xs = bc(0.0);
        for (a = 0; a < n; a++) xs += x[a] * S[a * n + b];
        s += xs * x[b];
    }
    return s;
}

/* One policy's outputs for a block: raw W' phi and clipped to the box, stored at raw and
   clipped (NU rows of B lanes each) and returned clipped in c.  Shared by actor and attacker. */
static inline __attribute__((always_inline)) void policy_block(const double* w, const double* ph, const double* box,
                                                               double* raw, double* clipped, vd* out) {
    long long f;
    int c;
    vd v[NU];
    for (c = 0; c < NU; c++) v[c] = bc(0.0);
    for (f = 0; f < NN; f++) {
        vd p = LD(ph + f * B);
        for (c = 0; c < NU; c++) v[c] += p * LD(w + (f * NU + c) * B);
    }
    for (c = 0; c < NU; c++) {
        ST(raw + c * B, v[c]);
        out[c] = VCLIP(v[c], box[c]);
        ST(clipped + c * B, out[c]);
    }
}

/* x_N of the B robots of block bk from the blocked states x [nblk][NX][B] -> o [n][B]. */
static inline void gather_block(long long M, long long bk, const double* x, const long long* nb, const double* mask,
                                double* o) {
    long long r, s, c;
    for (r = 0; r < B; r++) {
        long long i = bk * B + r;
        if (i >= M) { for (c = 0; c < NN; c++) o[c * B + r] = 0.0; continue; }
        for (c = 0; c < NX; c++) o[c * B + r] = x[(bk * NX + c) * B + r];
        for (s = 0; s < K; s++) {
            unsigned long long j = (unsigned long long)nb[i * K + s];
            double mk = mask[i * K + s];
            const double* src = x + (j / B) * NX * B + j % B;
            for (c = 0; c < NX; c++) o[(NX * (s + 1) + c) * B + r] = src[c * B] * mk;
        }
    }
}

/* Horizon step k of the learning pass (solvers/dslc.py: DSLCController.learning_pass) for all
   robots, in three sweeps over the blocks with the team-wide couplings between them:
   A. features, policies, prediction x(t + T) (all of them before the gather of x_N(t + T));
   B. reward, critic update, critic gradient; then the scatter-add G_i (robots in order);
   C. actor and attacker updates.  Returns sum_i zeta_i^2 (robots in order). */
DSLC_CLONES
double dslc_step(long long M, long long k, dslc_ws* ws) {
    const long long nblk = (M + B - 1) / B;
    const double* xc = ws->x[k & 1];
    double* xx = ws->x[(k + 1) & 1];
    double* xnc = ws->xn[k & 1];
    double* xnx = ws->xn[(k + 1) & 1];
    double* phic = ws->phic;
    double* th = ws->th;
    const long long* nb = ws->nb[k];
    const long long* nbn = ws->nb[k + 1];
    const double* mask = ws->mask[k];
    const double* maskn = ws->mask[k + 1];
    const double* par = ws->par[k];
    double *Wc = ws->Wc, *Ws = ws->Ws, *Wa = ws->Wa;
    const double *Pm = ws->P, *Q = ws->Q, *mats = ws->mats;
    const double *beta = ws->beta, *scal = ws->scal;
    double* scr = ws->scratch;
    double* xmaxp = ws->xmax;
    const long long track = ws->track_bound;
    const double T = scal[0], eta_c = scal[1], eta_s = scal[2], eta_a = scal[3];
    const double *bs = scal + 4, *ba = scal + 4 + NU;
    const long long att = ws->attacker, last_pen = ws->terminal_penalty && k == ws->n_steps - 1, first = k == 0;
    const long long lin_s = ws->actor_linear, lin_a = ws->attacker_linear;
    const double *Rs = mats, *Ra = mats + NU * NU, *Rsi = mats + 2 * NU * NU, *Rai = mats + 3 * NU * NU;
    long long bk, r, i, s;
    int a, b, c, d, f;
    double td = 0.0;
    double xm = track ? (first ? 0.0 : *xmaxp) : 0.0;

    if (first)
        for (bk = 0; bk < nblk; bk++) {
            double* xnb = xnc + bk * NN * B;
            double* pc = phic + bk * FF * B;
            vd xi[NN];
            gather_block(M, bk, xc, nb, mask, xnb);
            for (a = 0; a < NN; a++) xi[a] = LD(xnb + a * B);
            f = 0;
            for (a = 0; a < NN; a++) for (b = a; b < NN; b++) { ST(pc + f * B, xi[a] * xi[b]); f++; }
            ST(scr + (bk * S_ROWS + S_Q) * B, vquad(xi, Q, NN));
        }

#if DSLC_TANH_IN_C
    if (!lin_s || (att && !lin_a))
        for (bk = 0; bk < nblk; bk++)
            for (c = 0; c < NX; c++) ST(th + (bk * NX + c) * B, VMAP(tanh, LD(xc + (bk * NX + c) * B)));
#endif
    /* A. features, policies and the Euler prediction */
    for (bk = 0; bk < nblk; bk++) {
        double* sc = scr + bk * S_ROWS * B;
        const double* xnb = xnc + bk * NN * B;
        const double* xb = xc + bk * NX * B;
        double* tf = sc + S_TH * B;
        const double* ps = lin_s ? xnb : tf;
        const double* pa = lin_a ? xnb : tf;
        if (!lin_s || (att && !lin_a)) {
            /* tanh(x_N): tanh of each robot's own state (numpy's, in th) placed in the slots; exact
               because x * 1 == x and tanh(x * 0) == x * 0 (+-0 or NaN); other weights call tanh. */
            for (c = 0; c < NX; c++) ST(tf + c * B, LD(th + (bk * NX + c) * B));
            for (r = 0; r < B; r++) {
                i = bk * B + r;
                for (s = 0; s < K; s++) {
                    double mk = i < M ? mask[i * K + s] : 0.0;
                    unsigned long long j = i < M ? (unsigned long long)nb[i * K + s] : 0;
                    for (c = 0; c < NX; c++) {
                        double v = xnb[(NX * (s + 1) + c) * B + r];
                        tf[(NX * (s + 1) + c) * B + r] = mk == 1.0 ? th[((j / B) * NX + c) * B + j % B]
                                                                   : (mk == 0.0 ? v : tanh(v));
                    }
                }
            }
        }
        vd u[NU];
        policy_block(Ws + bk * NN * NU * B, ps, bs, sc + S_USR * B, sc + S_USC * B, u);
        if (att) {
            vd v[NU], be = LD(beta + bk * B);
            policy_block(Wa + bk * NN * NU * B, pa, ba, sc + S_UAR * B, sc + S_UAC * B, v);
            for (c = 0; c < NU; c++) u[c] = u[c] + be * v[c];
        }
        double* xo = xx + bk * NX * B;
#ifdef DSLC_VMODEL
        {
            double ub[NU * B], pb[NPAR * B], xd[NX * B];
            int q;
            for (c = 0; c < NU; c++) ST(ub + c * B, u[c]);
            for (r = 0; r < B; r++) {
                i = bk * B + r;
                for (q = 0; q < NPAR; q++) pb[q * B + r] = i < M ? par[i * NPAR + q] : 0.0;
            }
            dslc_vmodel(xnb, ub, pb, xd, sc + S_GM * B);
            for (c = 0; c < NX; c++) ST(xo + c * B, LD(xb + c * B) + T * LD(xd + c * B));
        }
#else
        for (r = 0; r < B; r++) {
            double xi[NN], ui[NU], xdot[NX], g[NX * NU];
            const double* arg[3];
            double* res[2];
            i = bk * B + r;
            if (i >= M) {
                for (c = 0; c < NX; c++) xo[c * B + r] = 0.0;
                for (c = 0; c < NX * NU; c++) sc[(S_GM + c) * B + r] = 0.0;
                continue;
            }
            for (a = 0; a < NN; a++) xi[a] = xnb[a * B + r];
            for (c = 0; c < NU; c++) ui[c] = u[c][r];
            arg[0] = xi; arg[1] = ui; arg[2] = par + i * NPAR;
            res[0] = xdot; res[1] = g;
            dslc_model(arg, res, 0, 0, 0);
            for (c = 0; c < NX; c++) xo[c * B + r] = xb[c * B + r] + T * xdot[c];
            for (c = 0; c < NX * NU; c++) sc[(S_GM + c) * B + r] = g[c];
        }
#endif
        if (track)
            for (r = 0; r < B && bk * B + r < M; r++)
                for (c = 0; c < NX; c++) {
                    double v = fabs(xo[c * B + r]);
                    if (!(v <= xm)) xm = v == v ? v : INFINITY;
                }
    }
    if (track) *xmaxp = xm;

    /* B. integral reward, critic, critic gradient at x_N(t) with the updated weights */
    for (bk = 0; bk < nblk; bk++) {
        double* sc = scr + bk * S_ROWS * B;
        const double* xnb = xnc + bk * NN * B;
        double* xjb = xnx + bk * NN * B;
        double* pc = phic + bk * FF * B;
        double* wp = Wc + bk * FF * B;
        vd xj[NN], xi[NN], sg[FF];   /* sigma kept for the update: the TD sums are its only other use */
        vd us[NU];
        gather_block(M, bk, xx, nbn, maskn, xjb);
        for (a = 0; a < NN; a++) { xj[a] = LD(xjb + a * B); xi[a] = LD(xnb + a * B); }
        vd qn = vquad(xj, Q, NN);
        vd q = LD(sc + S_Q * B);
        for (c = 0; c < NU; c++) us[c] = LD(sc + (S_USC + c) * B);
        vd rho = 0.5 * T * (q + qn) + T * vquad(us, Rs, NU);
        if (att) {
            vd ua[NU];
            for (c = 0; c < NU; c++) ua[c] = LD(sc + (S_UAC + c) * B);
            rho -= T * LD(beta + bk * B) * vquad(ua, Ra, NU);
        }
        ST(sc + S_Q * B, qn);
        vd zs = bc(0.0), ss = bc(0.0);
        if (last_pen) {
            const double* xo = xx + bk * NX * B;
            const double* P = Pm + bk * NX * NX * B;
            vd qp = bc(0.0);
            for (b = 0; b < NX; b++) {
                vd xs = bc(0.0);
                for (a = 0; a < NX; a++) xs += LD(xo + a * B) * LD(P + (a * NX + b) * B);
                qp += xs * LD(xo + b * B);
            }
            rho = rho + qp;
            for (f = 0; f < FF; f++) { vd g = -LD(pc + f * B); sg[f] = g; zs += g * LD(wp + f * B); ss += g * g; }
        } else {
            f = 0;
            for (a = 0; a < NN; a++) for (b = a; b < NN; b++) {
                vd pn = xj[a] * xj[b];
                vd g = pn - LD(pc + f * B);
                ST(pc + f * B, pn);
                sg[f] = g; zs += g * LD(wp + f * B); ss += g * g;
                f++;
            }
        }
        vd z = rho + zs;
        vd nrm = (1.0 + ss) * (1.0 + ss);
        vd rr = z / nrm;
        for (f = 0; f < FF; f++) ST(wp + f * B, LD(wp + f * B) - (eta_c * sg[f]) * rr);
        for (r = 0; r < B && bk * B + r < M; r++) td += z[r] * z[r];
        {
            vd gr[NN], g2[NN];
            double* grad = sc + S_GRAD * B;
            for (a = 0; a < NN; a++) { gr[a] = bc(0.0); g2[a] = bc(0.0); }
            f = 0;
            for (a = 0; a < NN; a++) for (b = a; b < NN; b++) {
                vd wf = LD(wp + f * B);
                gr[a] += wf * xi[b];
                g2[b] += wf * xi[a];
                f++;
            }
            for (a = 0; a < NN; a++) ST(grad + a * B, gr[a] + g2[a]);
        }
    }

    /* G_i: own slot, then the scatter-add of the neighbour slots (coupling at t), robots in order */
    for (bk = 0; bk < nblk; bk++) {
        double* sc = scr + bk * S_ROWS * B;
        for (c = 0; c < NX; c++) ST(sc + (S_G + c) * B, LD(sc + (S_GRAD + c) * B));
    }
    for (s = 0; s < K; s++)
        for (i = 0; i < M; i++) {
            unsigned long long j = (unsigned long long)nb[i * K + s];
            double mk = mask[i * K + s];
            const double* gi = scr + ((i / B) * S_ROWS + S_GRAD + NX * (s + 1)) * B + i % B;
            double* gj = scr + ((j / B) * S_ROWS + S_G) * B + j % B;
            for (c = 0; c < NX; c++) gj[c * B] += gi[c * B] * mk;
        }

    /* C. actor and attacker */
    for (bk = 0; bk < nblk; bk++) {
        double* sc = scr + bk * S_ROWS * B;
        const double* xnb = xnc + bk * NN * B;
        const double* tf = sc + S_TH * B;
        const double* ps = lin_s ? xnb : tf;
        const double* pa = lin_a ? xnb : tf;
        vd gG[NU], ts[NU], dl[NU];
        for (c = 0; c < NU; c++) {
            gG[c] = bc(0.0);
            for (a = 0; a < NX; a++) gG[c] += LD(sc + (S_G + a) * B) * LD(sc + (S_GM + c * NX + a) * B);
        }
        for (c = 0; c < NU; c++) {
            vd acc = (-0.5 * gG[0]) * Rsi[c * NU];
            for (d = 1; d < NU; d++) acc += (-0.5 * gG[d]) * Rsi[c * NU + d];
            ts[c] = VCLIP(acc, bs[c]);
        }
        {
            double* w = Ws + bk * NN * NU * B;
            for (c = 0; c < NU; c++) dl[c] = ts[c] - LD(sc + (S_USR + c) * B);
            for (f = 0; f < NN; f++) {
                vd e = eta_s * LD(ps + f * B);
                for (c = 0; c < NU; c++) ST(w + (f * NU + c) * B, LD(w + (f * NU + c) * B) + e * dl[c]);
            }
        }
        if (att) {
            double* w = Wa + bk * NN * NU * B;
            for (c = 0; c < NU; c++) {
                vd acc = (0.5 * gG[0]) * Rai[c * NU];
                for (d = 1; d < NU; d++) acc += (0.5 * gG[d]) * Rai[c * NU + d];
                ts[c] = VCLIP(acc, ba[c]);
            }
            for (c = 0; c < NU; c++) dl[c] = ts[c] - LD(sc + (S_UAR + c) * B);
            for (f = 0; f < NN; f++) {
                vd e = eta_a * LD(pa + f * B);
                for (c = 0; c < NU; c++) ST(w + (f * NU + c) * B, LD(w + (f * NU + c) * B) + e * dl[c]);
            }
        }
    }
    return td;
}

/* Weights and x0 into the blocked layout of the pass (out = 0), weights back (out = 1). */
void dslc_pack(long long M, long long out, dslc_ws* ws, const double* x0, double* Wc, double* Ws, double* Wa) {
    double *xb = ws->x[0], *Wcb = ws->Wc, *Wsb = ws->Ws, *Wab = ws->Wa;
    long long i, c, f;
    for (i = 0; i < M; i++) {
        long long bk = i / B, r = i % B;
        if (!out) for (c = 0; c < NX; c++) xb[(bk * NX + c) * B + r] = x0[i * NX + c];
        for (f = 0; f < FF; f++) {
            double* p = Wcb + (bk * FF + f) * B + r;
            if (out) Wc[i * FF + f] = *p; else *p = Wc[i * FF + f];
        }
        for (f = 0; f < NU * NN; f++) {
            double *ps = Wsb + (bk * NU * NN + f) * B + r, *pa = Wab + (bk * NU * NN + f) * B + r;
            if (out) { Ws[i * NU * NN + f] = *ps; Wa[i * NU * NN + f] = *pa; }
            else { *ps = Ws[i * NU * NN + f]; *pa = Wa[i * NU * NN + f]; }
        }
    }
}

/* The whole pass in one call (the tanh of the features computed in dslc_step): pack, the N
   steps, unpack.  Returns the sum over the steps of mean_i zeta_i^2. */
double dslc_pass(long long M, dslc_ws* ws, const double* x0, double* Wc, double* Ws, double* Wa) {
    long long k;
    double td = 0.0;
    dslc_pack(M, 0, ws, x0, Wc, Ws, Wa);
    for (k = 0; k < ws->n_steps; k++) td += dslc_step(M, k, ws) / M;
    dslc_pack(M, 1, ws, x0, Wc, Ws, Wa);
    return td;
}

int dslc_tanh_in_c(void) { return DSLC_TANH_IN_C; }


/* Deployment: u_s = clip(W_s' phi_s) [M, NU] and J = sum_i W_c,i' phi_c(x_N,i) (quadratic critic).
   phi_s [M, n] comes from the caller, or (feat_tanh, with libmvec's tanh) is computed here block by
   block into a buffer that stays in L1.  u_s has the sums of the pass's policy step; J is summed
   row by row, sum_a x_a (sum_{b >= a} x_b W_c,ab): short independent chains instead of one of
   n (n + 1) / 2 terms (J only feeds the stability check, which numpy sums in its own order). */
static inline void act_robot(const double* xi, const double* phi, const double* ws, const double* w, const double* box,
                             double* u, double* Ji) {
    int a, b, c, f;
    double v[NU], J = 0.0;
    for (c = 0; c < NU; c++) v[c] = 0.0;
#pragma GCC unroll 64
    for (f = 0; f < NN; f++)
        for (c = 0; c < NU; c++) v[c] += phi[f] * ws[NU * f + c];
    for (c = 0; c < NU; c++) u[c] = clipd(v[c], box[c]);
    f = 0;
#pragma GCC unroll 64
    for (a = 0; a < NN; a++) {
        double row = 0.0;
#pragma GCC unroll 64
        for (b = a; b < NN; b++) row += xi[b] * w[f + b - a];
        f += NN - a;
        J += xi[a] * row;
    }
    *Ji = J;
}

/* The arguments of dslc_act, mirrored in dslc_kernel.py by ActStruct (its size is checked at load):
   xn [M, n] (n must be NN), phis [M, n] the actor features (unused when feat_tanh and the library
   computes tanh itself), Ws [M, n, NU], box [NU], Wc [M, FF], us [M, NU] written. */
typedef struct {
    const double* xn;
    const double* phis;
    const double* Ws;
    const double* box;
    const double* Wc;
    double* us;
    long long M, n, feat_tanh;
} dslc_act_args;

DSLC_CLONES
double dslc_act(const dslc_act_args* args) {
    const long long M = args->M, n = args->n;
    const double *xn = args->xn, *phis = args->phis, *Ws = args->Ws, *box = args->box, *Wc = args->Wc;
    double* us = args->us;
    const int own = DSLC_TANH_IN_C && args->feat_tanh;
    long long i, r, e;
    double J = 0.0;
    if (n != NN) {
        for (i = 0; i < NU * M; i++) us[i] = NAN;
        return NAN;
    }
    for (i = 0; i < M; i += B) {
        const long long nv = M - i < B ? M - i : B;
        const double* ph = phis + i * NN;
        double buf[B * NN];
        if (own) {
            _Pragma("GCC unroll 1") for (e = 0; e < nv * NN; e++) buf[e] = tanh(xn[i * NN + e]);
            ph = buf;
        }
        for (r = 0; r < nv; r++) {
            double Ji;
            act_robot(xn + (i + r) * NN, ph + r * NN, Ws + (i + r) * NN * NU, Wc + (i + r) * FF, box, us + NU * (i + r),
                      &Ji);
            J += Ji;
        }
    }
    return J;
}

/* Sizes this library was built for (checked by dslc_kernel.py against its ctypes mirror). */
long long dslc_sizes(long long which) {
    switch (which) {
        case 0: return NX;
        case 1: return NU;
        case 2: return K;
        case 3: return (long long)sizeof(dslc_ws);
        case 4: return (long long)sizeof(dslc_act_args);
        default: return -1;
    }
}


/* ================================================================ the costate learner
   DSLCController._costate_pass of solvers/dslc.py (critic = "costate"): lambda = W_c' phi_c + b_c,
   u = clip(W' phi + b), phi = tanh(z / s) or z.  The Euler step and its Jacobians come from the
   generated dslc_vcostate (or costate_step robot by robot): (z [n], u [NU], p [NPAR], T) ->
   (x+ [NX], A [NX, n] column-major, B [NX, NU] column-major). */

/* Per-block scratch rows of the costate pass (each B doubles): u_s and u_a clipped [NU each],
   A [NX n], B [NX NU], lambda+ [n], G [NX], (dz+/dz)' lambda+ [n]. */
#define C_US 0
#define C_UA NU
#define C_A (2 * NU)
#define C_B (C_A + NX * NN)
#define C_LN (C_B + NX * NU)
#define C_G (C_LN + NN)
#define C_JT (C_G + NX)
#define C_ROWS (C_JT + NN)

/* The buffers of the costate pass (blocked = [block][row][lane]): x, xn as in dslc_ws; nb, mask,
   par, dest: per-step tables of the neighbours [M, K], mask [M, K], params [M, NPAR] and the
   blocked 0/1 destination weights [nblk][(K+1)^3][B] of the local Jacobian (entry (s, t, d): slot
   d of z_i receives A_r's block t for robot r in slot s of z_i+; solvers.dslc.slot_table of the
   couplings at t and t + T, one-hot); W_c [n][n] (feature, output), W_s, W_a [n][NU], b_c [n], b_s, b_a [NU]; P2 =
   P + P' [NX NX]; Q [n, n] and its nonzeros (qidx [nq][3]: row, column, index into Q; Q z sums
   them only: skipped zeros add nothing); mats = [R_s, R_a] (NU x NU row-major); beta [1]; scal = [T, eta_c,
   eta_s, eta_a, gamma, s, box_s (NU), box_a (NU)]; scratch [C_ROWS]; xmax as in dslc_ws; fz: the
   tanh features tanh(z / s) [n] at z (read [k & 1], written [(k + 1) & 1]), th: tanh(x+ / s) [NX]
   of every robot, gathered into the features at z+ (a gather of the robots' own tanh is the
   tanh of the gathered states: tanh(0) = 0 in masked slots). */
typedef struct {
    double* x[2];
    double* xn[2];
    double* fz[2];
    double* th;
    const long long* const* nb;
    const double* const* mask;
    const double* const* par;
    const double* const* dest;
    double* Wc;
    double* Ws;
    double* Wa;
    double* bc;
    double* bs;
    double* ba;
    const double* P2;
    const double* Q;
    const double* mats;
    const double* beta;
    const double* scal;
    const long long* qidx;
    long long nq;
    long long attacker, terminal_penalty, n_steps, actor_linear, attacker_linear, critic_linear, bias, track_bound;
    double* scratch;
    double* xmax;
} dslc_cws;

/* phi(z) of a block into o [n][B]: z itself (linear) or tanh(z / s), lane by lane. */
static inline __attribute__((always_inline)) void cfeatures(const double* z, long long linear, double s, double* o) {
    int a;
    for (a = 0; a < NN; a++) {
        vd v = LD(z + a * B);
        ST(o + a * B, linear ? v : VMAP(tanh, v / s));
    }
}

/* W' phi + b for a block: W [n][w][B], b [w][B] (bias added after the sum, as numpy's matmul + b). */
static inline __attribute__((always_inline)) vd caffine(const double* W, const double* b, const double* ph, int w,
                                                       int c) {
    int f;
    vd v = bc(0.0);
    for (f = 0; f < NN; f++) v += LD(ph + f * B) * LD(W + (f * w + c) * B);
    return v + LD(b + c * B);
}

/* Horizon step k of the costate pass for all robots: A. features, policies, the Euler step and
   its Jacobians (every block before the gather of z+); B. lambda+ at z+ (or the terminal
   penalty's gradient); G+ (scatter-add over the coupling at t + T, robots in order) and
   (dz+/dz)' lambda+ (robot by robot through the slot table); C. the actor, attacker and critic
   updates.  Returns sum_i |e_i|^2 (robots in order). */
DSLC_CLONES
double dslc_cstep(long long M, long long k, dslc_cws* ws) {
    const long long nblk = (M + B - 1) / B;
    const double* xc = ws->x[k & 1];
    double* xx = ws->x[(k + 1) & 1];
    double* xnc = ws->xn[k & 1];
    double* xnx = ws->xn[(k + 1) & 1];
    double* fzc = ws->fz[k & 1];
    double* fzx = ws->fz[(k + 1) & 1];
    double* th = ws->th;
    const long long* nb = ws->nb[k];
    const long long* nbn = ws->nb[k + 1];
    const double* mask = ws->mask[k];
    const double* maskn = ws->mask[k + 1];
    const double* par = ws->par[k];
    const double* dest = ws->dest[k];
    double *Wc = ws->Wc, *Ws = ws->Ws, *Wa = ws->Wa, *bcv = ws->bc, *bsv = ws->bs, *bav = ws->ba;
    const double *P2 = ws->P2, *Q = ws->Q, *mats = ws->mats, *beta = ws->beta, *scal = ws->scal;
    double* scr = ws->scratch;
    const long long track = ws->track_bound, att = ws->attacker, bias = ws->bias;
    const long long lin_s = ws->actor_linear, lin_a = ws->attacker_linear, lin_c = ws->critic_linear;
    const long long last_pen = ws->terminal_penalty && k == ws->n_steps - 1;
    const long long any_tanh = !lin_s || (att && !lin_a) || !lin_c;
    const double T = scal[0], eta_c = scal[1], eta_s = scal[2], eta_a = scal[3], gam = scal[4], sc_ = scal[5];
    const double *bs = scal + 6, *ba = scal + 6 + NU;
    const double *Rs = mats, *Ra = mats + NU * NU;
    long long bk, r, i, s, t;
    int a, b, c, f;
    double td = 0.0;
    double xm = track ? (k == 0 ? 0.0 : *ws->xmax) : 0.0;

    if (k == 0)
        for (bk = 0; bk < nblk; bk++) {
            gather_block(M, bk, xc, nb, mask, xnc + bk * NN * B);
            if (any_tanh) cfeatures(xnc + bk * NN * B, 0, sc_, fzc + bk * NN * B);
        }

    /* A. features, policies, the Euler step and its Jacobians */
    for (bk = 0; bk < nblk; bk++) {
        double* sc = scr + bk * C_ROWS * B;
        const double* zb = xnc + bk * NN * B;
        double* xo = xx + bk * NX * B;
        const double* fb = fzc + bk * NN * B;
        vd u[NU];
        for (c = 0; c < NU; c++) {
            vd v = VCLIP(caffine(Ws + bk * NN * NU * B, bsv + bk * NU * B, lin_s ? zb : fb, NU, c), bs[c]);
            ST(sc + (C_US + c) * B, v);
            u[c] = v;
        }
        if (att) {
            vd be = LD(beta + bk * B);
            for (c = 0; c < NU; c++) {
                vd v = VCLIP(caffine(Wa + bk * NN * NU * B, bav + bk * NU * B, lin_a ? zb : fb, NU, c), ba[c]);
                ST(sc + (C_UA + c) * B, v);
                u[c] = u[c] + be * v;
            }
        }
#ifdef DSLC_VMODEL
        {
            double ub[NU * B], pb[NPAR * B], tb[B];
            int q;
            for (c = 0; c < NU; c++) ST(ub + c * B, u[c]);
            for (r = 0; r < B; r++) {
                i = bk * B + r;
                for (q = 0; q < NPAR; q++) pb[q * B + r] = i < M ? par[i * NPAR + q] : 0.0;
                tb[r] = T;
            }
            dslc_vcostate(zb, ub, pb, tb, xo, sc + C_A * B, sc + C_B * B);
        }
#else
        for (r = 0; r < B; r++) {
            double zi[NN], ui[NU], xp[NX], Am[NX * NN], Bm[NX * NU];
            const double* arg[4];
            double* res[3];
            i = bk * B + r;
            if (i >= M) {
                for (c = 0; c < NX; c++) xo[c * B + r] = 0.0;
                for (c = 0; c < NX * NN; c++) sc[(C_A + c) * B + r] = 0.0;
                for (c = 0; c < NX * NU; c++) sc[(C_B + c) * B + r] = 0.0;
                continue;
            }
            for (a = 0; a < NN; a++) zi[a] = zb[a * B + r];
            for (c = 0; c < NU; c++) ui[c] = u[c][r];
            arg[0] = zi; arg[1] = ui; arg[2] = par + i * NPAR; arg[3] = &T;
            res[0] = xp; res[1] = Am; res[2] = Bm;
            costate_step(arg, res, 0, 0, 0);
            for (c = 0; c < NX; c++) xo[c * B + r] = xp[c];
            for (c = 0; c < NX * NN; c++) sc[(C_A + c) * B + r] = Am[c];
            for (c = 0; c < NX * NU; c++) sc[(C_B + c) * B + r] = Bm[c];
        }
#endif
        if (any_tanh)
            for (c = 0; c < NX; c++) ST(th + (bk * NX + c) * B, VMAP(tanh, LD(xo + c * B) / sc_));
        if (track)
            for (r = 0; r < B && bk * B + r < M; r++)
                for (c = 0; c < NX; c++) {
                    double v = fabs(xo[c * B + r]);
                    if (!(v <= xm)) xm = v == v ? v : INFINITY;
                }
    }
    if (track) *ws->xmax = xm;

    /* B. z+ and lambda+ */
    for (bk = 0; bk < nblk; bk++) {
        double* sc = scr + bk * C_ROWS * B;
        double* zn = xnx + bk * NN * B;
        double* ln = sc + C_LN * B;
        gather_block(M, bk, xx, nbn, maskn, zn);
        if (any_tanh) gather_block(M, bk, th, nbn, maskn, fzx + bk * NN * B);
        if (last_pen) {
            const double* xo = xx + bk * NX * B;
            const double* P = P2 + bk * NX * NX * B;
            for (a = 0; a < NX; a++) {
                vd v = bc(0.0);
                for (b = 0; b < NX; b++) v += LD(P + (a * NX + b) * B) * LD(xo + b * B);
                ST(ln + a * B, v);
            }
            for (a = NX; a < NN; a++) ST(ln + a * B, bc(0.0));
        } else {
            const double* ph = lin_c ? zn : fzx + bk * NN * B;
            for (c = 0; c < NN; c++) ST(ln + c * B, caffine(Wc + bk * NN * NN * B, bcv + bk * NN * B, ph, NN, c));
        }
    }

    /* G+_i: own slot of lambda+_i, then the scatter-add of the neighbour slots (coupling at t + T) */
    for (bk = 0; bk < nblk; bk++) {
        double* sc = scr + bk * C_ROWS * B;
        for (c = 0; c < NX; c++) ST(sc + (C_G + c) * B, LD(sc + (C_LN + c) * B));
    }
    for (s = 0; s < K; s++)
        for (i = 0; i < M; i++) {
            unsigned long long j = (unsigned long long)nbn[i * K + s];
            double mk = maskn[i * K + s];
            const double* li = scr + ((i / B) * C_ROWS + C_LN + NX * (s + 1)) * B + i % B;
            double* gj = scr + ((j / B) * C_ROWS + C_G) * B + j % B;
            for (c = 0; c < NX; c++) gj[c * B] += li[c * B] * mk;
        }

    /* (dz_i+/dz_i)' lambda+_i, a block at a time: robot r in slot s of z_i+ (A_r gathered lane by
       lane for s > 0), v_t = A_r[:, t]' lambda+_i[s] for every slot t of z_r, added to the slots d
       of z_i with the 0/1 weights dest[s, t, d] (all zero when q is not in z_i) */
    for (bk = 0; bk < nblk; bk++) {
        double* sc = scr + bk * C_ROWS * B;
        const double* wd = dest + bk * (K + 1) * (K + 1) * (K + 1) * B;
        vd out[NN];
        double Ag[NX * NN * B];
        for (a = 0; a < NN; a++) out[a] = bc(0.0);
        for (s = 0; s <= K; s++) {
            const double* Ab = sc + C_A * B;
            if (s > 0) {
                for (r = 0; r < B; r++) {
                    i = bk * B + r;
                    const long long rr = i < M ? nbn[i * K + s - 1] : 0;
                    const double* src = scr + ((rr / B) * C_ROWS + C_A) * B + rr % B;
                    for (a = 0; a < NX * NN; a++) Ag[a * B + r] = src[a * B];
                }
                Ab = Ag;
            }
            vd lam[NX];
            for (a = 0; a < NX; a++) lam[a] = LD(sc + (C_LN + s * NX + a) * B);
            for (t = 0; t <= K; t++) {
                vd v[NX];
                for (c = 0; c < NX; c++) {
                    v[c] = bc(0.0);
                    for (a = 0; a < NX; a++) v[c] += LD(Ab + ((t * NX + c) * NX + a) * B) * lam[a];
                }
                for (long long d = 0; d <= K; d++) {
                    vd w = LD(wd + ((s * (K + 1) + t) * (K + 1) + d) * B);
                    for (c = 0; c < NX; c++) out[d * NX + c] += w * v[c];
                }
            }
        }
        for (a = 0; a < NN; a++) ST(sc + (C_JT + a) * B, out[a]);
    }

    /* C. actor, attacker, critic */
    for (bk = 0; bk < nblk; bk++) {
        double* sc = scr + bk * C_ROWS * B;
        const double* zb = xnc + bk * NN * B;
        vd BG[NU], dh[NU], e[NN], z[NN], qz[NN];
        const double* ph = lin_c ? zb : fzc + bk * NN * B;
        for (c = 0; c < NU; c++) {
            BG[c] = bc(0.0);
            for (a = 0; a < NX; a++) BG[c] += LD(sc + (C_B + c * NX + a) * B) * LD(sc + (C_G + a) * B);
        }
        for (a = 0; a < NN; a++) { z[a] = LD(zb + a * B); qz[a] = bc(0.0); }
        for (f = 0; f < ws->nq; f++) {
            const long long* q3 = ws->qidx + 3 * f;
            qz[q3[0]] += z[q3[1]] * Q[q3[2]];
        }
        /* critic error with the weights from before the step: e = W_c' phi_c(z) + b_c - (2 Q z + gamma J' lambda+) */
        for (c = 0; c < NN; c++)
            e[c] = caffine(Wc + bk * NN * NN * B, bcv + bk * NN * B, ph, NN, c) - (2.0 * qz[c] + gam * LD(sc + (C_JT + c) * B));
        {   /* actor: dH/du_s = 2 R_s u_s + gamma B' G+ */
            double* w = Ws + bk * NN * NU * B;
            const double* ps = lin_s ? zb : fzc + bk * NN * B;
            for (c = 0; c < NU; c++) {
                vd ru = bc(0.0);
                for (a = 0; a < NU; a++) ru += LD(sc + (C_US + a) * B) * Rs[c * NU + a];
                dh[c] = 2.0 * ru + gam * BG[c];
            }
            for (f = 0; f < NN; f++) {
                vd p = eta_s * LD(ps + f * B);
                for (c = 0; c < NU; c++) ST(w + (f * NU + c) * B, LD(w + (f * NU + c) * B) - p * dh[c]);
            }
            if (bias)
                for (c = 0; c < NU; c++) ST(bsv + (bk * NU + c) * B, LD(bsv + (bk * NU + c) * B) - eta_s * dh[c]);
        }
        if (att) {  /* attacker: dH/du_a = beta (gamma B' G+ - 2 R_a u_a), ascent */
            double* w = Wa + bk * NN * NU * B;
            const double* pa = lin_a ? zb : fzc + bk * NN * B;
            vd be = LD(beta + bk * B);
            for (c = 0; c < NU; c++) {
                vd ru = bc(0.0);
                for (a = 0; a < NU; a++) ru += LD(sc + (C_UA + a) * B) * Ra[c * NU + a];
                dh[c] = be * (gam * BG[c] - 2.0 * ru);
            }
            for (f = 0; f < NN; f++) {
                vd p = eta_a * LD(pa + f * B);
                for (c = 0; c < NU; c++) ST(w + (f * NU + c) * B, LD(w + (f * NU + c) * B) + p * dh[c]);
            }
            if (bias)
                for (c = 0; c < NU; c++) ST(bav + (bk * NU + c) * B, LD(bav + (bk * NU + c) * B) + eta_a * dh[c]);
        }
        {
            double* w = Wc + bk * NN * NN * B;
            vd es = bc(0.0);
            for (f = 0; f < NN; f++) {
                vd p = eta_c * LD(ph + f * B);
                for (c = 0; c < NN; c++) ST(w + (f * NN + c) * B, LD(w + (f * NN + c) * B) - p * e[c]);
            }
            if (bias)
                for (c = 0; c < NN; c++) ST(bcv + (bk * NN + c) * B, LD(bcv + (bk * NN + c) * B) - eta_c * e[c]);
            for (c = 0; c < NN; c++) es += e[c] * e[c];
            for (r = 0; r < B && bk * B + r < M; r++) td += es[r];
        }
    }
    return td;
}

/* x0 and the weights into the blocked layout of the costate pass (out = 0), the weights back (out = 1). */
static void cpack_one(long long M, long long out, long long rows, double* blocked, double* flat) {
    long long i, f;
    for (i = 0; i < M; i++) {
        long long bk = i / B, r = i % B;
        for (f = 0; f < rows; f++) {
            double* p = blocked + (bk * rows + f) * B + r;
            if (out) flat[i * rows + f] = *p; else *p = flat[i * rows + f];
        }
    }
}

/* The whole costate pass in one call.  w = [W_c, W_s, W_a, b_c, b_s, b_a] (C-contiguous [M, ...]
   each); returns the sum over the steps of mean_i |e_i|^2. */
double dslc_cpass(long long M, dslc_cws* ws, const double* x0, double* const* w) {
    long long k;
    double td = 0.0;
    cpack_one(M, 0, NX, ws->x[0], (double*)x0);
    cpack_one(M, 0, NN * NN, ws->Wc, w[0]);
    cpack_one(M, 0, NN * NU, ws->Ws, w[1]);
    cpack_one(M, 0, NN * NU, ws->Wa, w[2]);
    cpack_one(M, 0, NN, ws->bc, w[3]);
    cpack_one(M, 0, NU, ws->bs, w[4]);
    cpack_one(M, 0, NU, ws->ba, w[5]);
    for (k = 0; k < ws->n_steps; k++) td += dslc_cstep(M, k, ws) / M;
    cpack_one(M, 1, NN * NN, ws->Wc, w[0]);
    cpack_one(M, 1, NN * NU, ws->Ws, w[1]);
    cpack_one(M, 1, NN * NU, ws->Wa, w[2]);
    cpack_one(M, 1, NN, ws->bc, w[3]);
    cpack_one(M, 1, NU, ws->bs, w[4]);
    cpack_one(M, 1, NU, ws->ba, w[5]);
    return td;
}

long long dslc_csizes(void) { return (long long)sizeof(dslc_cws); }

/* Deployment of the costate learner: u_s = clip(W_s' phi_s + b_s) [M, NU] and J = sum_i 1/2 z_i'
   lambda_i(z_i) (lambda = W_c' phi_c + b_c), phi = tanh(z / s) or z, on the caller's row-major
   arrays xn [M, n], W_s [M, n, NU], b_s [M, NU], W_c [M, n, n], b_c [M, n].  Mirrored in
   dslc_kernel.py by CostateActStruct (its size is checked at load). */
typedef struct {
    const double* xn;
    const double* Ws;
    const double* bs;
    const double* Wc;
    const double* bc;
    const double* box;
    double* us;
    long long M, n, actor_linear, critic_linear;
    double scale;
} dslc_cact_args;

DSLC_CLONES
double dslc_cact(const dslc_cact_args* args) {
    const long long M = args->M;
    const double *xn = args->xn, *Ws = args->Ws, *bs = args->bs, *Wc = args->Wc, *bcv = args->bc, *box = args->box;
    const double s = args->scale;
    double* us = args->us;
    long long i, e;
    int a, c, f;
    double J = 0.0;
    if (args->n != NN) {
        for (i = 0; i < NU * M; i++) us[i] = NAN;
        return NAN;
    }
    for (i = 0; i < M; i += B) {
        const long long nv = M - i < B ? M - i : B;
        double th[B * NN];
        _Pragma("GCC unroll 1") for (e = 0; e < nv * NN; e++) th[e] = tanh(xn[i * NN + e] / s);
        for (long long r = 0; r < nv; r++) {
            const double* z = xn + (i + r) * NN;
            const double* ps = args->actor_linear ? z : th + r * NN;
            const double* pc = args->critic_linear ? z : th + r * NN;
            const double* w = Ws + (i + r) * NN * NU;
            const double* wc = Wc + (i + r) * NN * NN;
            double v[NU], lam[NN], Ji = 0.0;
            for (c = 0; c < NU; c++) v[c] = 0.0;
            for (f = 0; f < NN; f++)
                for (c = 0; c < NU; c++) v[c] += ps[f] * w[f * NU + c];
            for (c = 0; c < NU; c++) us[(i + r) * NU + c] = clipd(v[c] + bs[(i + r) * NU + c], box[c]);
            for (a = 0; a < NN; a++) lam[a] = 0.0;
            for (f = 0; f < NN; f++)
                for (a = 0; a < NN; a++) lam[a] += pc[f] * wc[f * NN + a];
            for (a = 0; a < NN; a++) Ji += z[a] * (lam[a] + bcv[(i + r) * NN + a]);
            J += 0.5 * Ji;
        }
    }
    return J;
}

long long dslc_cact_size(void) { return (long long)sizeof(dslc_cact_args); }
