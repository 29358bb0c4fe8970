r"""Compiled C kernel of the DSLC / DRHRL learner (private to :mod:`solvers.dslc`).

The numpy learner in :mod:`solvers.dslc` is the reference; this module is an optional
accelerated path that computes the same learning pass (same update laws, same order of
updates, same clipping, same NaN propagation) in C, and the deployment act.  Numbers agree
with the numpy path up to floating-point reassociation (the neighbour scatter-add, the critic
value J of the act) and the last bits of sin, cos and tanh (libm or glibc's libmvec against
numpy's own SIMD functions); the tests check 1e-12 on the weights after three passes.

Why C: at M = 1000 a pass of N = 20 horizon steps is ~50 numpy calls per step on small
[M, <= 36] arrays, so the numpy path is bound by per-call overhead and memory traffic
(~2.3 us per robot per step).  Why this layout: a scalar loop over robots is bound by the
latency of its long sequential sums (TD error, critic gradient: 36 terms per robot) and by
libm's sin and cos.  The pass therefore runs on blocks of ``BLOCK`` = 8 robots, one SIMD vector
per quantity with lane r = robot r of the block ("vertical" SIMD, GCC generic vectors): each
lane does the scalar code's operations in the scalar code's order, so a lane is bit-identical
to the scalar loop while 8 robots share each dependency chain; the error model is evaluated a
block at a time, with libmvec's vector sin and cos where available.  Measured at M = 1000 on the
2-core development machine (a pass: 20 steps): ~2.5 ms, against ~8-9 ms for the scalar kernel
with one C call per step it replaced and ~47 ms for numpy.

The error model is **not** hand-written here: its C code is generated from the same SX
expressions as the numpy path (``model.dynamics`` and ``model.input_matrix``), either by
:func:`_block_model_source` (one vector statement per SX instruction, repeated instructions
emitted once) or, for an operation that emitter does not know, by CasADi
(:class:`casadi.CodeGenerator`), called robot by robot.

Builds (:func:`_variants`, tried in this order; the first that compiles and loads is used and
named in the controller's manifest note): block model with libmvec (glibc >= 2.22; with vector
tanh from glibc 2.35, the policy features are computed in C too and the pass is one C call,
else numpy's ``np.tanh`` runs between per-step calls), the same without vector tanh (a library
cached by a newer glibc may not load), block model with libm, CasADi model per robot, and
the latter without ``target_clones``.  The SIMD code is compiled for AVX-512, AVX2 and baseline
x86-64 (``target_clones``) and the CPU picks its clone at load time, so a library cached in a
home directory shared by different machines is safe (no ``-march=native``).  Flags
:data:`CFLAGS` (``-O3 -ffp-contract=off -fno-math-errno``): no fast-math and no FMA contraction,
so IEEE semantics, NaN propagation and the written order of every sum are kept (reassociating
flags gained 5-15% on the scalar kernel, not worth the looser agreement).  Libraries are
cached on disk by the sha256 of compiler, flags, link libraries and source
(``$DSLC_KERNEL_CACHE``, default ``$XDG_CACHE_HOME/dslc-workbench/kernels`` or ``~/.cache/...``;
a temporary directory if that is not writable) and in-process (failed builds too, so they are
not retried at every reset).

Supported configuration (anything else falls back to numpy): critic features
``quadratic``; actor and attacker features ``tanh`` or ``linear``; ``prediction="model"``
with ``integrator="euler"``; both terminals; neighbourhood dimension up to :data:`MAX_N`.
If no compiler is available or every build fails, :class:`KernelUnavailable` is raised with
the reason and :mod:`solvers.dslc` falls back.
"""

from __future__ import annotations

import ctypes
import hashlib
from pathlib import Path

import numpy as np

from workbench import native

FEATURE_CODES = {"tanh": 0, "linear": 1}

#: Robots per block of the blocked (structure-of-arrays) layout of the pass.
BLOCK = 8

#: Compiler flags.  No fast-math and no FMA contraction: every sum keeps its written order.
CFLAGS = ("-O3", "-fPIC", "-shared", "-ffp-contract=off", "-fno-math-errno")


_from_buffer, _addressof = ctypes.c_char.from_buffer, ctypes.addressof


def address(a: np.ndarray) -> int:
    """Data address of a C-contiguous array: ~0.6 us through the buffer protocol, where
    ``ndarray.ctypes.data`` costs ~2 us (read-only or empty arrays take that path)."""
    try:
        return _addressof(_from_buffer(a))
    except (TypeError, ValueError, BufferError):
        return a.ctypes.data


class KernelUnavailable(RuntimeError):
    """The C kernel cannot be built or loaded (the message says why)."""


_PRELUDE_C = r"""
#include <math.h>

#define K DSLC_K
#define NN (4 * (DSLC_K + 1))
#define FF (NN * (NN + 1) / 2)
#define B DSLC_B
#define NPAR (2 * DSLC_K + 3)
#define LANES for (r = 0; r < B; r++)

/* Per-block scratch rows (each B doubles): u_s raw, u_a raw, u_s clipped, u_a clipped, g [4, 2]
   column-major, critic gradient [n], G [4], x_N' Q x_N at the current step, tanh features [n]. */
#define S_USR 0
#define S_UAR 2
#define S_USC 4
#define S_UAC 6
#define S_GM 8
#define S_GRAD 16
#define S_G (16 + NN)
#define S_Q (20 + NN)
#define S_TH (21 + NN)
#define S_ROWS (21 + 2 * NN)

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
   fully unrolled loop, lane by lane with branches (40% of the step's time when measured). */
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
"""

_KERNEL_C = r"""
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

/* x_N of the B robots of block bk from the blocked states x [nblk][4][B] -> o [n][B]. */
/* One policy's two outputs for a block: raw W' phi and clipped to the box, stored at raw and
   clipped (rows of B lanes) and returned clipped.  Shared by the actor and the attacker. */
static inline __attribute__((always_inline)) void policy_block(const double* w, const double* ph, const double* box,
                                                               double* raw, double* clipped, vd* c0, vd* c1) {
    long long f;
    vd v0 = bc(0.0), v1 = bc(0.0);
    for (f = 0; f < NN; f++) {
        vd p = LD(ph + f * B);
        v0 += p * LD(w + (f * 2) * B);
        v1 += p * LD(w + (f * 2 + 1) * B);
    }
    ST(raw, v0);
    ST(raw + B, v1);
    *c0 = VCLIP(v0, box[0]);
    *c1 = VCLIP(v1, box[1]);
    ST(clipped, *c0);
    ST(clipped + B, *c1);
}

static inline void gather_block(long long M, long long bk, const double* x, const long long* nb, const double* mask,
                                double* o) {
    long long r, s, c;
    for (r = 0; r < B; r++) {
        long long i = bk * B + r;
        if (i >= M) { for (c = 0; c < NN; c++) o[c * B + r] = 0.0; continue; }
        for (c = 0; c < 4; c++) o[c * B + r] = x[(bk * 4 + c) * B + r];
        for (s = 0; s < K; s++) {
            unsigned long long j = (unsigned long long)nb[i * K + s];
            double mk = mask[i * K + s];
            const double* src = x + (j / B) * 4 * B + j % B;
            for (c = 0; c < 4; c++) o[(4 * (s + 1) + c) * B + r] = src[c * B] * mk;
        }
    }
}

/* Horizon step k of the learning pass (solvers/dslc.py: DSLCController.learning_pass) for all
   robots, in three sweeps over the blocks with the team-wide couplings between them:
   A. features, policies, prediction x(t + T) (all of them before the gather of x_N(t + T));
   B. reward, critic update, critic gradient; then the scatter-add G_i (robots in order);
   C. actor and attacker updates.
   ptr (Workspace.ptr; blocked = [block][row][lane]): 0, 1 x [4] (step k reads k & 1, writes the
   other), 2, 3 x_N [n] (likewise), 4 phi_c [F] at x_N(t), 5 tanh(x) [4], 6, 7, 8 per-step
   tables of the neighbours [M, K] int64, mask [M, K] and params [M, 2K + 3] addresses,
   9 W_c [F], 10 W_s [n][2], 11 W_a [n][2], 12 P [16], 13 Q [n, n], 14 [R_s, R_a, R_s^-1, R_a^-1]
   (2x2 row-major each), 15 beta [1], 16 [T, eta_c, eta_s, eta_a, box_s (2), box_a (2)],
   17 flags [attacker, terminal penalty, N, actor linear, attacker linear, track bound], 18 scratch
   [S_ROWS], 19 xmax [1]: with the track-bound flag, max over the predicted states x(t + T) of the
   window so far of |x_i,c| (INFINITY once a NaN was predicted; the retry rule of solvers/dslc.py).
   Returns sum_i zeta_i^2 (robots in order). */
DSLC_CLONES
double dslc_step(long long M, long long k, void** ptr) {
    const long long nblk = (M + B - 1) / B;
    const double* xc = (const double*)ptr[k & 1];
    double* xx = (double*)ptr[(k + 1) & 1];
    double* xnc = (double*)ptr[2 + (k & 1)];
    double* xnx = (double*)ptr[2 + ((k + 1) & 1)];
    double* phic = (double*)ptr[4];
    double* th = (double*)ptr[5];
    const long long* nb = ((const long long* const*)ptr[6])[k];
    const long long* nbn = ((const long long* const*)ptr[6])[k + 1];
    const double* mask = ((const double* const*)ptr[7])[k];
    const double* maskn = ((const double* const*)ptr[7])[k + 1];
    const double* par = ((const double* const*)ptr[8])[k];
    double *Wc = (double*)ptr[9], *Ws = (double*)ptr[10], *Wa = (double*)ptr[11];
    const double *Pm = (const double*)ptr[12], *Q = (const double*)ptr[13], *mats = (const double*)ptr[14];
    const double *beta = (const double*)ptr[15], *scal = (const double*)ptr[16];
    const long long* flags = (const long long*)ptr[17];
    double* scr = (double*)ptr[18];
    double* xmaxp = (double*)ptr[19];
    const long long track = flags[5];
    const double T = scal[0], eta_c = scal[1], eta_s = scal[2], eta_a = scal[3];
    const double bs[2] = {scal[4], scal[5]}, ba[2] = {scal[6], scal[7]};
    const long long att = flags[0], last_pen = flags[1] && k == flags[2] - 1, first = k == 0;
    const long long lin_s = flags[3], lin_a = flags[4];
    const double *Rs = mats, *Ra = mats + 4, *Rsi = mats + 8, *Rai = mats + 12;
    long long bk, r, i, s;
    int a, b, c, f;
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
            for (c = 0; c < 4; c++) ST(th + (bk * 4 + c) * B, VMAP(tanh, LD(xc + (bk * 4 + c) * B)));
#endif
    /* A. features, policies and the Euler prediction */
    for (bk = 0; bk < nblk; bk++) {
        double* sc = scr + bk * S_ROWS * B;
        const double* xnb = xnc + bk * NN * B;
        const double* xb = xc + bk * 4 * B;
        double* tf = sc + S_TH * B;
        const double* ps = lin_s ? xnb : tf;
        const double* pa = lin_a ? xnb : tf;
        if (!lin_s || (att && !lin_a)) {
            /* tanh(x_N): tanh of each robot's own state (numpy's, in th) placed in the slots; exact
               because x * 1 == x and tanh(x * 0) == x * 0 (+-0 or NaN); other weights call tanh. */
            for (c = 0; c < 4; c++) ST(tf + c * B, LD(th + (bk * 4 + c) * B));
            for (r = 0; r < B; r++) {
                i = bk * B + r;
                for (s = 0; s < K; s++) {
                    double mk = i < M ? mask[i * K + s] : 0.0;
                    unsigned long long j = i < M ? (unsigned long long)nb[i * K + s] : 0;
                    for (c = 0; c < 4; c++) {
                        double v = xnb[(4 * (s + 1) + c) * B + r];
                        tf[(4 * (s + 1) + c) * B + r] = mk == 1.0 ? th[((j / B) * 4 + c) * B + j % B]
                                                                  : (mk == 0.0 ? v : tanh(v));
                    }
                }
            }
        }
        vd u0, u1;
        policy_block(Ws + bk * NN * 2 * B, ps, bs, sc + S_USR * B, sc + S_USC * B, &u0, &u1);
        if (att) {
            vd v0, v1, be = LD(beta + bk * B);
            policy_block(Wa + bk * NN * 2 * B, pa, ba, sc + S_UAR * B, sc + S_UAC * B, &v0, &v1);
            u0 = u0 + be * v0;
            u1 = u1 + be * v1;
        }
        double* xo = xx + bk * 4 * B;
#ifdef DSLC_VMODEL
        {
            double ub[2 * B], pb[NPAR * B], xd[4 * B];
            int q;
            ST(ub, u0);
            ST(ub + B, u1);
            for (r = 0; r < B; r++) {
                i = bk * B + r;
                for (q = 0; q < NPAR; q++) pb[q * B + r] = i < M ? par[i * NPAR + q] : 0.0;
            }
            dslc_vmodel(xnb, ub, pb, xd, sc + S_GM * B);
            for (c = 0; c < 4; c++) ST(xo + c * B, LD(xb + c * B) + T * LD(xd + c * B));
        }
#else
        for (r = 0; r < B; r++) {
            double xi[NN], ui[2], xdot[4], g[8];
            const double* arg[3];
            double* res[2];
            i = bk * B + r;
            if (i >= M) {
                for (c = 0; c < 4; c++) xo[c * B + r] = 0.0;
                for (c = 0; c < 8; c++) sc[(S_GM + c) * B + r] = 0.0;
                continue;
            }
            for (a = 0; a < NN; a++) xi[a] = xnb[a * B + r];
            ui[0] = u0[r]; ui[1] = u1[r];
            arg[0] = xi; arg[1] = ui; arg[2] = par + i * NPAR;
            res[0] = xdot; res[1] = g;
            dslc_model(arg, res, 0, 0, 0);
            for (c = 0; c < 4; c++) xo[c * B + r] = xb[c * B + r] + T * xdot[c];
            for (c = 0; c < 8; c++) sc[(S_GM + c) * B + r] = g[c];
        }
#endif
        if (track)
            for (r = 0; r < B && bk * B + r < M; r++)
                for (c = 0; c < 4; c++) {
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
        gather_block(M, bk, xx, nbn, maskn, xjb);
        for (a = 0; a < NN; a++) { xj[a] = LD(xjb + a * B); xi[a] = LD(xnb + a * B); }
        vd qn = vquad(xj, Q, NN);
        vd q = LD(sc + S_Q * B);
        vd us[2] = {LD(sc + S_USC * B), LD(sc + (S_USC + 1) * B)};
        vd rho = 0.5 * T * (q + qn) + T * vquad(us, Rs, 2);
        if (att) {
            vd ua[2] = {LD(sc + S_UAC * B), LD(sc + (S_UAC + 1) * B)};
            rho -= T * LD(beta + bk * B) * vquad(ua, Ra, 2);
        }
        ST(sc + S_Q * B, qn);
        vd zs = bc(0.0), ss = bc(0.0);
        if (last_pen) {
            const double* xo = xx + bk * 4 * B;
            const double* P = Pm + bk * 16 * B;
            vd qp = bc(0.0);
            for (b = 0; b < 4; b++) {
                vd xs = bc(0.0);
                for (a = 0; a < 4; a++) xs += LD(xo + a * B) * LD(P + (a * 4 + b) * B);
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
        for (c = 0; c < 4; c++) ST(sc + (S_G + c) * B, LD(sc + (S_GRAD + c) * B));
    }
    for (s = 0; s < K; s++)
        for (i = 0; i < M; i++) {
            unsigned long long j = (unsigned long long)nb[i * K + s];
            double mk = mask[i * K + s];
            const double* gi = scr + ((i / B) * S_ROWS + S_GRAD + 4 * (s + 1)) * B + i % B;
            double* gj = scr + ((j / B) * S_ROWS + S_G) * B + j % B;
            for (c = 0; c < 4; c++) gj[c * B] += gi[c * B] * mk;
        }

    /* C. actor and attacker */
    for (bk = 0; bk < nblk; bk++) {
        double* sc = scr + bk * S_ROWS * B;
        const double* xnb = xnc + bk * NN * B;
        const double* tf = sc + S_TH * B;
        const double* ps = lin_s ? xnb : tf;
        const double* pa = lin_a ? xnb : tf;
        vd gG[2], ts[2];
        for (c = 0; c < 2; c++) {
            gG[c] = bc(0.0);
            for (a = 0; a < 4; a++) gG[c] += LD(sc + (S_G + a) * B) * LD(sc + (S_GM + c * 4 + a) * B);
        }
        for (c = 0; c < 2; c++) ts[c] = VCLIP((-0.5 * gG[0]) * Rsi[c * 2] + (-0.5 * gG[1]) * Rsi[c * 2 + 1], bs[c]);
        {
            double* w = Ws + bk * NN * 2 * B;
            vd d0 = ts[0] - LD(sc + S_USR * B), d1 = ts[1] - LD(sc + (S_USR + 1) * B);
            for (f = 0; f < NN; f++) {
                vd e = eta_s * LD(ps + f * B);
                ST(w + (f * 2) * B, LD(w + (f * 2) * B) + e * d0);
                ST(w + (f * 2 + 1) * B, LD(w + (f * 2 + 1) * B) + e * d1);
            }
        }
        if (att) {
            double* w = Wa + bk * NN * 2 * B;
            for (c = 0; c < 2; c++) ts[c] = VCLIP((0.5 * gG[0]) * Rai[c * 2] + (0.5 * gG[1]) * Rai[c * 2 + 1], ba[c]);
            vd d0 = ts[0] - LD(sc + S_UAR * B), d1 = ts[1] - LD(sc + (S_UAR + 1) * B);
            for (f = 0; f < NN; f++) {
                vd e = eta_a * LD(pa + f * B);
                ST(w + (f * 2) * B, LD(w + (f * 2) * B) + e * d0);
                ST(w + (f * 2 + 1) * B, LD(w + (f * 2 + 1) * B) + e * d1);
            }
        }
    }
    return td;
}

/* Weights and x0 into the blocked layout of the pass (out = 0), weights back (out = 1). */
void dslc_pack(long long M, long long out, void** ptr, const double* x0, double* Wc, double* Ws, double* Wa) {
    double *xb = (double*)ptr[0], *Wcb = (double*)ptr[9], *Wsb = (double*)ptr[10], *Wab = (double*)ptr[11];
    long long i, c, f;
    for (i = 0; i < M; i++) {
        long long bk = i / B, r = i % B;
        if (!out) for (c = 0; c < 4; c++) xb[(bk * 4 + c) * B + r] = x0[i * 4 + c];
        for (f = 0; f < FF; f++) {
            double* p = Wcb + (bk * FF + f) * B + r;
            if (out) Wc[i * FF + f] = *p; else *p = Wc[i * FF + f];
        }
        for (f = 0; f < 2 * NN; f++) {
            double *ps = Wsb + (bk * 2 * NN + f) * B + r, *pa = Wab + (bk * 2 * NN + f) * B + r;
            if (out) { Ws[i * 2 * NN + f] = *ps; Wa[i * 2 * NN + f] = *pa; }
            else { *ps = Ws[i * 2 * NN + f]; *pa = Wa[i * 2 * NN + f]; }
        }
    }
}

/* The whole pass in one call (the tanh of the features computed in dslc_step): pack, the N
   steps, unpack.  Returns the sum over the steps of mean_i zeta_i^2. */
double dslc_pass(long long M, void** ptr, const double* x0, double* Wc, double* Ws, double* Wa) {
    const long long n_steps = ((const long long*)ptr[17])[2];
    long long k;
    double td = 0.0;
    dslc_pack(M, 0, ptr, x0, Wc, Ws, Wa);
    for (k = 0; k < n_steps; k++) td += dslc_step(M, k, ptr) / M;
    dslc_pack(M, 1, ptr, x0, Wc, Ws, Wa);
    return td;
}

int dslc_tanh_in_c(void) { return DSLC_TANH_IN_C; }

/* Deployment: u_s = clip(W_s' phi_s) [M, 2] and J = sum_i W_c,i' phi_c(x_N,i) (quadratic critic).
   phi_s [M, n] comes from the caller, or (feat_tanh, with libmvec's tanh) is computed here block by
   block into a buffer that stays in L1.  u_s has the sums of the pass's policy step; J is summed
   row by row, sum_a x_a (sum_{b >= a} x_b W_c,ab): short independent chains instead of one of
   n (n + 1) / 2 terms (J only feeds the stability check, which numpy sums in its own order). */
static inline void act_robot(const double* xi, const double* phi, const double* ws, const double* w, const double* box,
                             double* u, double* Ji) {
    int a, b, f;
    double v0 = 0.0, v1 = 0.0, J = 0.0;
#pragma GCC unroll 64
    for (f = 0; f < NN; f++) {
        v0 += phi[f] * ws[2 * f];
        v1 += phi[f] * ws[2 * f + 1];
    }
    u[0] = clipd(v0, box[0]);
    u[1] = clipd(v1, box[1]);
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

DSLC_CLONES
double dslc_act(long long M, long long n, const double* xn, const double* phis, const double* Ws, const double* box,
                const double* Wc, double* us, long long feat_tanh) {
    const int own = DSLC_TANH_IN_C && feat_tanh;
    long long i, r, e;
    double J = 0.0;
    if (n != NN) {
        for (i = 0; i < 2 * M; i++) us[i] = NAN;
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
            act_robot(xn + (i + r) * NN, ph + r * NN, Ws + (i + r) * NN * 2, Wc + (i + r) * FF, box, us + 2 * (i + r),
                      &Ji);
            J += Ji;
        }
    }
    return J;
}
"""

#: Largest neighbourhood dimension built (the step keeps n (n + 1) / 2 vectors on the stack).
MAX_N = 64

_MEMO: dict[str, "Kernel | str"] = {}   # built kernels, and the reason of failed builds


def _model_source(model) -> str:
    """CasADi-generated C of (x_N, u, p) -> (xdot [4], g [4, 2] column-major) as ``dslc_model``."""
    import casadi as ca

    n, k = model.state_dim, model.slots
    xn, u, p = ca.SX.sym("x_N", n), ca.SX.sym("u", 2), ca.SX.sym("p", 2 * k + 3)
    fun = ca.Function("dslc_model", [xn, u, p], [model.dynamics(xn, u, p), ca.reshape(model.input_matrix(xn, p), 8, 1)])
    cg = ca.CodeGenerator("dslc_model_gen", {"with_header": False, "casadi_real": "double",
                                             "casadi_int": "long long int"})
    cg.add(fun)
    code = cg.dump()
    if "if (sz_w) *sz_w = 0;" not in code or "if (sz_iw) *sz_iw = 0;" not in code:
        raise KernelUnavailable("the generated model needs a work vector this kernel does not pass")
    return code


#: SX operations the block model emitter knows: C expressions on generic vectors of B lanes, each
#: the scalar operation lane by lane (libm functions through VMAP).
_VUNARY = {"OP_NEG": "(-{0})", "OP_SQ": "({0} * {0})", "OP_TWICE": "(2.0 * {0})", "OP_SIN": "VMAP(sin, {0})",
           "OP_COS": "VMAP(cos, {0})", "OP_TAN": "VMAP(tan, {0})", "OP_SQRT": "VMAP(sqrt, {0})",
           "OP_FABS": "VMAP(fabs, {0})", "OP_EXP": "VMAP(exp, {0})", "OP_LOG": "VMAP(log, {0})",
           "OP_TANH": "VMAP(tanh, {0})", "OP_ATAN": "VMAP(atan, {0})"}
_VBINARY = {"OP_ADD": "({0} + {1})", "OP_SUB": "({0} - {1})", "OP_MUL": "({0} * {1})", "OP_DIV": "({0} / {1})"}


def _block_model_source(model) -> str:
    """C of the error model for the B robots of a block as ``dslc_vmodel`` (generic vectors).

    Emitted from the instruction list of the same CasADi Function as :func:`_model_source`,
    one vector statement per SX instruction, so every lane computes the scalar code's
    operations; identical instructions (the SX graph repeats e.g. ``cos(x_2)`` 11 times) are
    emitted once.  Raises ``NotImplementedError`` for an operation it does not know (the
    kernel then calls the CasADi code robot by robot).
    """
    import casadi as ca

    n, k = model.state_dim, model.slots
    xn, u, p = ca.SX.sym("x_N", n), ca.SX.sym("u", 2), ca.SX.sym("p", 2 * k + 3)
    fun = ca.Function("dslc_model", [xn, u, p], [model.dynamics(xn, u, p), ca.reshape(model.input_matrix(xn, p), 8, 1)])
    if [fun.nnz_out(i) for i in range(2)] != [4, 8]:
        raise NotImplementedError("sparse model outputs")
    names = {getattr(ca, key): key for key in dir(ca) if key.startswith("OP_")}
    slot: dict[int, str] = {}      # work slot -> variable holding its current value
    seen: dict[tuple, str] = {}    # value number -> variable
    body = []
    for i in range(fun.n_instructions()):
        op = names.get(fun.instruction_id(i), "?")
        arg, out = fun.instruction_input(i), fun.instruction_output(i)
        if op == "OP_OUTPUT":
            body.append(f"    ST(out{out[0]} + {out[1]} * B, {slot[arg[0]]});")
            continue
        if op == "OP_CONST":
            value = float(fun.instruction_constant(i))
            if not np.isfinite(value):
                raise NotImplementedError("non-finite constant")
            key, expr = (op, value.hex()), f"bc({value.hex()})"
        elif op == "OP_INPUT":
            key, expr = (op, arg[0], arg[1]), f"LD(in{arg[0]} + {arg[1]} * B)"
        elif op == "OP_ASSIGN":
            slot[out[0]] = slot[arg[0]]
            continue
        elif op in _VUNARY:
            key = (op, slot[arg[0]])
            expr = _VUNARY[op].format(slot[arg[0]])
        elif op in _VBINARY:
            key = (op, slot[arg[0]], slot[arg[1]])
            expr = _VBINARY[op].format(slot[arg[0]], slot[arg[1]])
        else:
            raise NotImplementedError(op)
        var = seen.get(key)
        if var is None:
            var = seen[key] = f"v{i}"
            body.append(f"    const vd {var} = {expr};")
        slot[out[0]] = var
    return ("static inline void dslc_vmodel(const double* in0, const double* in1, const double* in2, double* out0,\n"
            "                               double* out1) {\n" + "\n".join(body) + "\n}\n")


def compile_library(source: str, cc: str | None = None, libs: tuple[str, ...] = ("-lm",)) -> Path:
    """Compile ``source`` with this kernel's flags (:func:`workbench.native.compile_library`:
    cached by the sha256 of compiler, flags, libraries and source); return its path.

    Raises
    ------
    KernelUnavailable
        No compiler (``$CC`` or ``gcc`` not found) or the build failed (compiler message).
    """
    try:
        return native.compile_library(source, flags=CFLAGS, cc=cc, prefix="dslc", libs=libs)
    except native.CompilerUnavailable as exc:
        raise KernelUnavailable(str(exc)) from None


class Kernel:
    """ctypes bindings of the compiled step, pack and act functions for one error model."""

    def __init__(self, path: Path, variant: str = ""):
        lib = ctypes.CDLL(str(path))
        vp, ll, d = ctypes.c_void_p, ctypes.c_longlong, ctypes.c_double
        self.step = lib.dslc_step
        self.step.restype = d
        self.step.argtypes = [ll, ll, vp]
        self.pack = lib.dslc_pack
        self.pack.restype = None
        self.pack.argtypes = [ll, ll, vp, vp, vp, vp, vp]
        self.pass_ = lib.dslc_pass
        self.pass_.restype = d
        self.pass_.argtypes = [ll, vp, vp, vp, vp, vp]
        self.act = lib.dslc_act
        self.act.restype = d
        self.act.argtypes = [ll, ll, vp, vp, vp, vp, vp, vp, ll]
        #: True: the library computes tanh itself (libmvec); else numpy's np.tanh is used.
        self.tanh_in_c = bool(lib.dslc_tanh_in_c())
        self.path, self.variant = str(path), variant


def _aligned(count: int) -> np.ndarray:
    """``count`` zero doubles at a 64-byte boundary (a block row of 8 lanes is one cache line)."""
    buf = np.zeros(count + 8)
    skip = (-buf.ctypes.data % 64) // 8
    return buf[skip:skip + count]


def _blocked(a: np.ndarray, nblk: int) -> np.ndarray:
    """[M, r] -> [nblk, r, BLOCK] flat (robot i at block i // BLOCK, lane i % BLOCK; padding zero)."""
    m, rows = a.shape
    pad = np.zeros((nblk * BLOCK, rows))
    pad[:m] = a
    out = _aligned(nblk * rows * BLOCK)
    out[...] = pad.reshape(nblk, BLOCK, rows).transpose(0, 2, 1).ravel()
    return out


class Workspace:
    """Blocked buffers of one team size for :func:`learning_pass` (allocated once per reset).

    Every per-robot array is [block][row][lane] (:func:`_blocked`): the kernel's vectors are
    rows of BLOCK robots.  ``consts`` = (P [M, 4, 4], Q [n, n], [R_s, R_a, R_s^-1, R_a^-1] (2x2
    row-major each), beta [M], [T, eta_c, eta_s, eta_a, box_s (2), box_a (2)], attacker).
    """

    def __init__(self, m: int, k: int, n_steps: int, consts, actor: str, attacker_kind: str, terminal_penalty: bool,
                 track_bound: bool = False):
        n = 4 * (k + 1)
        f = n * (n + 1) // 2
        nblk = -(-m // BLOCK)
        z = lambda rows: _aligned(nblk * rows * BLOCK)  # noqa: E731
        P, Q, mats, beta, scal, attacker = consts
        self.m, self.n_steps, self.attacker = m, n_steps, bool(attacker)
        self.shapes = ((m, f), (m, n, 2), (m, n, 2))           # W_c, W_s, W_a (the C code trusts them)
        self.x, self.xn, self.phic, self.th = [z(4), z(4)], [z(n), z(n)], z(f), z(4)
        self.W = (z(f), z(2 * n), z(2 * n))
        self.P, self.Q, self.mats, self.scal = _blocked(P.reshape(m, 16), nblk), Q, mats, scal
        self.beta = _blocked(beta.reshape(m, 1), nblk)
        lin_s, lin_a = actor == "linear", attacker_kind == "linear"
        self.tanh = not lin_s or (self.attacker and not lin_a)
        self.flags = np.array([int(self.attacker), int(terminal_penalty), n_steps, int(lin_s), int(lin_a),
                               int(track_bound)], np.int64)
        self.scratch = z(21 + 2 * n)
        #: max |x_i,c| over the predicted states of the last pass (with ``track_bound``).
        self.xmax = np.zeros(1)
        self.tables = np.zeros((3, n_steps + 1), np.uint64)   # per step: neighbours, mask, params addresses
        # The pointer table of dslc_step (its order; see the C source).
        arrays = (*self.x, *self.xn, self.phic, self.th, *self.tables, *self.W, self.P, self.Q, self.mats, self.beta,
                  self.scal, self.flags, self.scratch, self.xmax)
        self.ptr = np.array([a.ctypes.data for a in arrays], np.uint64)
        self.ptr_addr = self.ptr.ctypes.data


def learning_pass(kernel: Kernel, ws: Workspace, x0: np.ndarray, steps, Wc, Ws, Wa) -> float:
    """One pass in place on the C-contiguous weights.

    ``steps`` are the addresses (neighbours int64 [M, K], mask float [M, K], params float [M, NP])
    of the N + 1 steps, ``x0`` C-contiguous [M, 4].  One C call when the library computes the
    tanh features itself (or none are needed); otherwise one call per step, with numpy's
    ``np.tanh`` of the blocked state in between.  Returns the sum over the N steps of
    mean_i zeta_i^2.
    """
    m = ws.m
    if x0.shape != (m, 4) or Wc.shape != ws.shapes[0] or Ws.shape != ws.shapes[1] or Wa.shape != ws.shapes[2]:
        raise ValueError(f"learning pass of {m} robots got x0 {x0.shape}, W_c {Wc.shape}, W_s {Ws.shape}, "
                         f"W_a {Wa.shape}")
    ws.tables.T[...] = steps
    args = (address(x0), address(Wc), address(Ws), address(Wa))
    if kernel.tanh_in_c or not ws.tanh:
        return kernel.pass_(m, ws.ptr_addr, *args)
    pack, step_fn, pa_ = kernel.pack, kernel.step, ws.ptr_addr
    pack(m, 0, pa_, *args)
    x, th = ws.x, ws.th
    td = 0.0
    for k in range(ws.n_steps):
        np.tanh(x[k & 1], out=th)
        td += step_fn(m, k, pa_) / m
    pack(m, 1, pa_, *args)
    return td


def _variants(model):
    """(name, source, libs) of the builds to try, fastest first."""
    head = f"#define DSLC_K {int(model.slots)}\n#define DSLC_B {BLOCK}\n"
    try:
        vmodel = _block_model_source(model)
    except NotImplementedError:
        vmodel = None
    if vmodel is not None:
        body = "#define DSLC_VMODEL\n" + _PRELUDE_C + vmodel + _KERNEL_C
        mvec = ("-lmvec", "-lm")
        yield "block model, libmvec", head + "#define DSLC_MVEC\n" + body, mvec
        # A library cached by a machine with a newer glibc (vector tanh) may not load on this one.
        yield "block model, libmvec sin/cos", head + "#define DSLC_MVEC\n#define DSLC_NO_MVEC_TANH\n" + body, mvec
        yield "block model", head + body, ("-lm",)
    body = _PRELUDE_C + _model_source(model) + "\n" + _KERNEL_C
    yield "CasADi model per robot", head + body, ("-lm",)
    # No target_clones (compilers or C libraries without ifunc): the baseline ISA only.
    yield "CasADi model per robot, baseline ISA", head + "#define DSLC_NO_CLONES\n" + body, ("-lm",)


def kernel_for(model) -> Kernel:
    """The compiled kernel for ``model`` (built once per source, then memoised).

    Builds are tried fastest first (:func:`_variants`): a C library without libmvec, a compiler
    without ``target_clones`` or a cached library that does not load here moves on to the next.
    Raises :class:`KernelUnavailable` with the first reason if none can be built.
    """
    if model.state_dim > MAX_N:
        raise KernelUnavailable(f"neighbourhood dimension {model.state_dim} > {MAX_N}")
    why = []
    for name, source, libs in _variants(model):
        key = hashlib.sha256("\0".join((source, *libs)).encode()).hexdigest()
        hit = _MEMO.get(key)
        if isinstance(hit, str):  # failed before in this process: not retried at every reset
            why.append(hit)
            continue
        if hit is not None:
            return hit
        try:
            hit = Kernel(compile_library(source, libs=libs), name)
        except KernelUnavailable as exc:
            why.append(_MEMO.setdefault(key, f"{name}: {exc}"))
            continue
        except OSError as exc:
            why.append(_MEMO.setdefault(key, f"{name}: compiled kernel failed to load: {exc}"))
            continue
        _MEMO[key] = hit
        return hit
    raise KernelUnavailable(why[0])
