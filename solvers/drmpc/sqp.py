r"""SQP with exact condensed Hessians for DRMPC's scenario epigraph (part of :mod:`solvers.drmpc`).

Robot i's defence against S attack scenarios :math:`a_1..a_S` is

.. math::

    \min_{s \in \mathcal U_s} \varphi(s), \qquad \varphi(s) = \max_{j} J_i(s, a_j),

the epigraph problem of :mod:`solvers.drmpc` with the states eliminated (single shooting).

Derivatives (:class:`ScenarioModel`)
------------------------------------
Along scenario j the prediction is :math:`x_{k+1} = F_k(x_k, v_k)` (one RK4 step, neighbours'
predictions and reference as parameters) with :math:`v_k = s_k + \beta a_{j,k}`, and
:math:`J = \sum_k \ell_k + x_N^\top P x_N`,
:math:`\ell_k = T(x_{N_i,k}^\top Q x_{N_i,k} + s_k^\top R_s s_k - \beta a_k^\top R_a a_k)`.
With :math:`A_k, B_k` the step's Jacobians and the costates

.. math::

    \lambda_N = 2 P x_N, \qquad \lambda_k = 2T\, Q_{i\cdot}\, x_{N_i,k} + A_k^\top \lambda_{k+1},

the gradients are :math:`\partial J / \partial s_k = 2T R_s s_k + B_k^\top \lambda_{k+1}` and
:math:`\partial J / \partial a_k = \beta B_k^\top \lambda_{k+1} - 2T\beta R_a a_k`, and the exact
Hessian in s is the condensed sum

.. math::

    H = \sum_{k=0}^{N-1} Z_k^\top L_k Z_k + 2 S_N^\top P S_N, \quad
    Z_k = \begin{bmatrix} S_k \\ E_k \end{bmatrix}, \quad
    L_k = \begin{bmatrix} 2T Q_{ii} & 0 \\ 0 & 2T R_s \end{bmatrix}
          + \sum_{c=1}^{4} \lambda_{k+1,c} \nabla^2_{(x, v)} F_{k,c},

:math:`S_k = \partial x_k / \partial s` (:math:`S_{k+1} = A_k S_k + B_k E_k`), :math:`E_k`
the selector of :math:`s_k`.  CasADi supplies only the per-step quantities (:math:`F_k`,
:math:`A_k, B_k` and the four 6 x 6 Hessians of :math:`F_k`, by AD).  Default path: one C
call per evaluation (in the SQP one call per iterate: every scenario's costs and gradients,
Hessians only where :math:`\mu_j > 0`, and :math:`H_\mu = \sum_j \mu_j H_j` formed in C),
the CasADi-generated step functions plus the recursions written in C
(``scenario_eval.c``, sized by #defines, compiled once per neighbourhood shape through
:mod:`workbench.native`; ~10x the
speed of the reference).  Reference path (no compiler, or ``kernel="casadi"``): CasADi's
virtual machine for the step functions, the recursions as two solves with the lifted
block-bidiagonal matrix in numpy.

Iteration (:class:`EpigraphSQP`)
--------------------------------
At the current s, with multipliers :math:`\mu` of the previous QP (first iteration: those
passed in, the previous round's or step's, else the worst scenario alone), solve the dense QP in :math:`z = (\delta, \tau)`

.. math::

    \min_{\delta, \tau}\ \tfrac12 \delta^\top H_\mu \delta + \tau
    \quad\text{s.t.}\quad J_j + \nabla_s J_j^\top \delta - \varphi \le \tau\ (j = 1..S),
    \qquad \underline u_s \le s + \delta \le \bar u_s,

:math:`H_\mu = \sum_j \mu_j H_j`, the Hessian of the epigraph's Lagrangian (only the
scenarios with :math:`\mu_j > 0` need their Hessians evaluated; so the iteration
converges quadratically near a solution: the Gauss-Newton metric, which ignores the dynamics'
curvature, converged only linearly, 10-40 iterations, because the scenarios' Hessians differ
by ~25 % at the paper's attack box).  :math:`H_\mu` is made positive definite if
needed (negative eigenvalues replaced by a tenth of their magnitude, ``NEGATIVE_CURVATURE``,
floored at ``MIN_CURVATURE`` times the largest: 1 % of the iterations at 2 robots, beta 0.5,
20 % at 6 robots, 90 % at 6 robots, beta 1).  DAQP (dual active set, CasADi ``conic``) solves the QP; :math:`\tau` gets the negligible weight
``TAU_WEIGHT`` (DAQP needs a positive definite Hessian).  Backtracking on :math:`\varphi`
(Armijo with the model's first-order change).  Stop when the model predicts a decrease
:math:`\le` ``tol`` :math:`\cdot \max(1, |\varphi|)`: s is then stationary for the
scenario problem to that accuracy (a local statement: the model is the convexified one).

Why not the NLP solvers: IPOPT on the multiple-shooting epigraph needs ~6 iterations of ~2 ms;
here an iteration is one compiled second-order sweep, a few numpy recursions and a 41-variable
QP.  Every CasADi call goes through :meth:`casadi.Function.buffer` (in place on numpy arrays):
the ordinary call's numpy -> DM conversion costs ~10x DAQP's solve at this size.
"""

from __future__ import annotations

import ctypes
from dataclasses import dataclass

import casadi as ca
import numpy as np
from scipy.linalg import lapack

from workbench import native
from workbench.model import BufferedFunction

#: Weight of tau^2 / 2 in the QP (DAQP needs H > 0; tau is O(the decrease), so negligible).
TAU_WEIGHT = 1e-9
#: Armijo fraction and smallest step of the backtracking line search.
ARMIJO, MIN_STEP = 1e-4, 1e-6
#: A negative eigenvalue of the QP Hessian is replaced by this fraction of its magnitude.
#: Mirroring it (fraction 1) makes the model as curved upwards as the function is curved
#: downwards, so steps along concave directions come out too short (docs/measurements.md, DRMPC).
NEGATIVE_CURVATURE = 0.1
#: Smallest eigenvalue of the convexified QP Hessian relative to its largest.
MIN_CURVATURE = 1e-8


class DenseQP:
    r"""Dense QP :math:`\min \tfrac12 z^\top H z + g^\top z` s.t. ``lba <= A z <= uba``,
    ``lbx <= z <= ubx`` with DAQP (CasADi ``conic``), QRQP if DAQP returns no finite point
    within the bounds."""

    def __init__(self, n: int, m: int):
        sp = {"h": ca.Sparsity.dense(n, n), "a": ca.Sparsity.dense(m, n)}
        # primal_tol: DAQP's default 1e-6 would leave tau 1e-6 off its constraint; the model
        # change is recomputed from delta anyway (EpigraphSQP.solve).
        self._daqp = BufferedFunction(ca.conic("drmpc_qp_daqp", "daqp", sp,
                                       {"error_on_fail": False, "daqp": {"primal_tol": 1e-10}}))
        self._qrqp = ca.conic("drmpc_qp_qrqp", "qrqp", sp, {"error_on_fail": False, "print_iter": False,
                                                              "print_header": False, "print_info": False})
        names = self._daqp.function.name_in()
        self._slot = {k: names.index(k) for k in ("h", "g", "a", "lba", "uba", "lbx", "ubx")}
        self._lam_a = self._daqp.function.name_out().index("lam_a")
        self._lam_x = self._daqp.function.name_out().index("lam_x")
        self.fallbacks = 0

    def solve(self, H, g, A, lba, uba, lbx, ubx, *, solver: str = "daqp"):
        """(z [n], multipliers of the rows of A [m]), or None if no feasible point is returned.

        ``solver="qrqp"`` skips DAQP (used when DAQP's answer is doubted, see
        :meth:`daqp_succeeded`)."""
        if solver == "qrqp":
            return self._solve_qrqp(H, g, A, lba, uba, lbx, ubx)
        ins, slot = self._daqp.inputs, self._slot
        # Column-major buffers: H is symmetric (its row-major ravel is its column-major one), A is not.
        ins[slot["h"]][...] = H.ravel()
        ins[slot["a"]][...] = A.T.ravel()
        for key, val in (("g", g), ("lba", lba), ("uba", uba), ("lbx", lbx), ("ubx", ubx)):
            ins[slot[key]][...] = val
        # NaN first: CasADi's DAQP interface can return without writing x (failed set-up), and
        # the persistent buffer would then hand back the previous QP's solution.
        self._daqp.outputs[0].fill(np.nan)
        self._daqp.outputs[self._lam_x].fill(0.0)
        self._daqp._eval()
        z = self._daqp.outputs[0].copy()
        if self._feasible(z, A, lba, uba, lbx, ubx):
            return z, self._daqp.outputs[self._lam_a].copy()
        # Checked by the bounds rather than stats() (which costs more than the solve).
        return self._solve_qrqp(H, g, A, lba, uba, lbx, ubx)

    def kkt_residual(self, H, g, A, z, lam_a, lba, uba, lbx, ubx) -> float:
        r"""Largest violation of the QP's optimality conditions at (z, lam_a) and the last lam_x.

        Used instead of DAQP's status, which buffered evaluation does not record: stationarity
        :math:`Hz + g + A^\top\lambda_a + \lambda_x = 0` and complementarity with CasADi's
        signs (positive multipliers at upper bounds, negative at lower ones)."""
        lam_x = self._daqp.outputs[self._lam_x]
        stat = float(np.abs(H @ z + g + A.T @ lam_a + lam_x).max())
        Az = A @ z
        comp = 0.0
        for lam, val, lo, hi in ((lam_x, z, lbx, ubx), (lam_a, Az, lba, uba)):
            up, down = np.maximum(lam, 0.0), np.maximum(-lam, 0.0)
            gap_up = np.where(np.isfinite(hi), hi - val, np.where(up > 0, np.inf, 0.0))
            gap_down = np.where(np.isfinite(lo), val - lo, np.where(down > 0, np.inf, 0.0))
            comp = max(comp, float(np.max(up * np.abs(gap_up))), float(np.max(down * np.abs(gap_down))))
        return max(stat, comp)

    def _solve_qrqp(self, H, g, A, lba, uba, lbx, ubx):
        self.fallbacks += 1
        sol = self._qrqp(h=H, g=g, a=A, lba=lba, uba=uba, lbx=lbx, ubx=ubx)
        z = np.asarray(sol["x"]).ravel()
        return (z, np.asarray(sol["lam_a"]).ravel()) if self._feasible(z, A, lba, uba, lbx, ubx) else None

    @staticmethod
    def _feasible(z, A, lba, uba, lbx, ubx, tol: float = 1e-6) -> bool:
        # Only finiteness and the bounds: the SQP recomputes the model change from delta, so a
        # row of A off by DAQP's tolerance (seen: 1.6e-7) is harmless, and retrying it cost 1 ms.
        return bool(np.isfinite(z).all() and (z - lbx).min() >= -tol and (ubx - z).min() >= -tol)


def _eval_source(step0, step1, step2, layout) -> tuple[str, int, int]:
    """C source of the evaluation kernel for one shape (the CasADi-generated step functions, the
    sizes as #defines, then ``scenario_eval.c``), and the lengths of its work vectors."""
    from importlib.resources import files

    fns = (step0, step1, step2)
    cg = ca.CodeGenerator("drmpc_eval_gen", {"with_header": False, "casadi_real": "double",
                                             "casadi_int": "long long int"})
    for f in fns:
        cg.add(f)
    nw = max(int(f.sz_w()) for f in fns)
    defs = (f"#define DRMPC_NW {max(nw, 1)}\n#define DRMPC_NARG {max(int(f.sz_arg()) for f in fns)}\n"
            f"#define DRMPC_NRES {max(int(f.sz_res()) for f in fns)}\n"
            f"#define NX {layout.nx}\n#define NU {layout.nu}\n#define K4 {layout.nx * layout.slots}\n"
            f"#define NP {layout.n_params}\n")
    body = files("solvers.drmpc").joinpath("scenario_eval.c").read_text()
    return cg.dump() + "\n" + defs + body, max(nw, 1), max(max(int(f.sz_iw()) for f in fns), 1)


class EvalArgs(ctypes.Structure):
    """The argument struct ``drmpc_args`` of ``scenario_eval.c`` (the same fields, in order)."""

    _d, _p, _ll = ctypes.c_double, ctypes.c_void_p, ctypes.c_longlong
    _fields_ = [("S", _ll), ("N", _ll), ("order", _ll), ("s", _p), ("A", _p), ("x0", _p), ("nb", _p), ("par", _p),
                ("beta", _d), ("P", _p), ("P2", _p), ("Q", _p), ("Rs", _p), ("Ra", _p), ("L0", _p), ("T", _d),
                ("J", _p), ("X", _p), ("dJds", _p), ("dJda", _p), ("H", _p), ("work", _p), ("iwork", _p), ("mu", _p)]


class AscentArgs(ctypes.Structure):
    """The argument struct ``drmpc_ascent_args`` of ``scenario_eval.c`` (the same fields, in order)."""

    _d, _p, _ll = ctypes.c_double, ctypes.c_void_p, ctypes.c_longlong
    _fields_ = [("ev", _p), ("K", _ll), ("steps", _ll), ("U", _p), ("J", _p), ("G", _p), ("box", _p),
                ("min_gain", _d), ("first_step", _d), ("grow", _d), ("tau_min", _d), ("tau_max", _d), ("shrink", _d),
                ("d", _p)]


#: Compiler flags of the evaluation kernel: :data:`workbench.native.DEFAULT_FLAGS` (-O2: the
#: generated derivatives are straight-line code; the recursions vectorise as written; no fast-math).
EVAL_FLAGS = native.DEFAULT_FLAGS


def _eval_kernel(step0, step1, step2, layout):
    """(ctypes function, work length, iwork length, note) or (None, 0, 0, reason).

    The library is loaded only after the cache's check (:func:`workbench.native.load_library`),
    and used only if it reports this model's sizes (``drmpc_sizes``: NX, NU, K4, NP, the work
    length and both structs); a library without the symbols is a fallback too."""
    path = None
    try:
        source, nw, niw = _eval_source(step0, step1, step2, layout)
        path = native.compile_library(source, flags=EVAL_FLAGS, prefix="drmpc_eval")
        lib = native.load_library(path)
        sizes = lib.drmpc_sizes
        sizes.restype, sizes.argtypes = ctypes.c_longlong, [ctypes.c_longlong]
        got = tuple(sizes(i) for i in range(7))
        want = (layout.nx, layout.nu, layout.nx * layout.slots, layout.n_params, nw,
                ctypes.sizeof(EvalArgs), ctypes.sizeof(AscentArgs))
        if got != want:
            return None, 0, 0, (f"{path}: built for (NX, NU, K4, NP, work, structs) = {got}, this model needs {want}")
        fn = lib.drmpc_eval
        fn.restype = ctypes.c_int
        fn.argtypes = [ctypes.POINTER(EvalArgs)]
        asc = lib.drmpc_ascent
        asc.restype = ctypes.c_int
        asc.argtypes = [ctypes.POINTER(AscentArgs)]
    except (native.CompilerUnavailable, OSError) as exc:
        return None, 0, 0, str(exc)
    except AttributeError as exc:   # a library without this kernel's symbols
        return None, 0, 0, f"{path}: not a DRMPC evaluation kernel ({exc})"
    return (fn, asc), nw, niw, "compiled C (CasADi-generated step derivatives + recursions)"


class Context:
    """Per-solve constants of one theta (see :meth:`ScenarioModel.context`), for any number of
    scenarios: the reference path's tiles over S scenarios are built on first use per S."""

    __slots__ = ("theta", "x0", "nb", "par", "beta", "P", "P2", "ptr", "_tiles")

    def __init__(self, theta, x0, nb, par, beta, P, P2):
        self.theta, self.x0, self.nb, self.par, self.beta = theta, x0, nb, par, beta
        self.P, self.P2 = P, P2
        # Addresses looked up once: ndarray.ctypes costs ~1 us per access.
        self.ptr = tuple(a.ctypes.data for a in (x0, nb, par)) + (beta,) + tuple(a.ctypes.data for a in (P, P2))
        self._tiles: dict = {}

    def tiles(self, S: int):
        """(nb0, nb1, par_tiled, nb_pad) of the reference path for S scenarios."""
        hit = self._tiles.get(S)
        if hit is None:
            N = self.par.shape[0]
            hit = self._tiles[S] = (np.tile(self.nb[:N], (S, 1)), np.tile(self.nb[1:], (S, 1)),
                                    np.tile(self.par, (S, 1)), np.broadcast_to(self.nb[None, :N], (S, N, self.nb.shape[1])))
        return hit


class ScenarioModel:
    r"""Costs, gradients and exact Hessians of :math:`J_i(s, a_j)` for S scenarios (this module's docstring).

    Two implementations with the same results: the compiled kernel (``scenario_eval.c`` with the
    CasADi-generated step functions; default when a C compiler works) and the reference
    (CasADi functions evaluated by CasADi, recursions in numpy as a lifted LU).

    Parameters
    ----------
    rollout : casadi.Function
        ``(u_s [2N], u_a [2N], theta) -> X [4, N+1]`` (expected-input prediction).
    steps : tuple of casadi.Function
        One RK4 step ``(x [4], v [2], nb0 [4K], nb1 [4K], p [2K+3])`` -> ``x_next``; ->
        ``(x_next, A [4, 4], B [4, 2])``; -> ``(x_next, A, B, D [36, 4])`` with column c of D
        the column-major vec of the 6 x 6 Hessian :math:`\nabla^2_{(x, v)} F_c`.
    layout : solvers.drmpc.Layout
    T : float
    Q : ndarray [n, n]
        State weight over :math:`x_{N_i}`.
    R_s, R_a : ndarray [2, 2]
    kernel : {"auto", "reference"}
        "auto": the compiled kernel if it builds, else the reference.
    """

    def __init__(self, rollout, steps, layout, T: float, Q, R_s, R_a, *, kernel: str = "auto"):
        self.N, self.K, self.layout, self.T = layout.steps, layout.slots, layout, float(T)
        nx, nu = self.nx, self.nu = layout.nx, layout.nu
        self._fn = {"rollout": rollout, "first": steps[1], "second": steps[2]}
        self._mapped: dict = {}
        self.Q = np.ascontiguousarray(Q, float)
        self.R_s, self.R_a = np.ascontiguousarray(R_s, float), np.ascontiguousarray(R_a, float)
        nz = nx + nu
        self._L0 = np.zeros((nz, nz))
        self._L0[:nx, :nx] = 2 * self.T * self.Q[:nx, :nx]
        self._L0[nx:, nx:] = 2 * self.T * self.R_s
        N = self.N
        self.kernel, self.kernel_note = "reference", "reference: CasADi functions, numpy recursions"
        if kernel != "reference" and nx * (self.K + 1) > 64:
            self.kernel_note += f" (neighbourhood dimension {nx * (self.K + 1)} > 64, the compiled kernel's limit)"
        elif kernel != "reference":
            fn, nw, niw, note = _eval_kernel(*steps, layout)
            if fn is not None:
                (self._kernel, self._ascent_kernel), self.kernel, self.kernel_note = fn, "c", note
                self._work = np.zeros(nw + N * (nx * nx + nx * nu + nz * nz * nx + nx + nu) + 3 * nx * nu * N + (nu * N) ** 2)
                self._iwork = np.zeros(niw, np.int64)
                self._none = np.zeros(1)
                self._bufs: dict = {}
            else:
                self.kernel_note += f" ({note})"
        # Index sets of the lifted block matrices of the reference path (block sub-diagonal
        # 4x4, block diagonals 4x4 / 4x2 / 2x2), row-major within each block, blocks in step order.
        blk = np.arange(N)

        def blocks(rows, cols, r, c, shift=0):
            i = (r * (blk[shift:] - shift)[:, None, None] + np.arange(rows)[None, :, None] + 0 * np.arange(cols)[None, None, :])
            j = (c * (blk[shift:] - shift)[:, None, None] + 0 * np.arange(rows)[None, :, None] + np.arange(cols)[None, None, :])
            return i.ravel(), j.ravel()

        self._sub_rows, self._sub_cols = blocks(nx, nx, nx, nx, shift=1)
        self._sub_rows = self._sub_rows + nx
        self._bd4_rows, self._bd4_cols = blocks(nx, nx, nx, nx)
        self._diag_rows, self._diag_cols = blocks(nx, nu, nx, nu)
        self._bd2_rows, self._bd2_cols = blocks(nu, nu, nu, nu)

    def _call(self, kind: str, count: int, *args):
        key = (kind, count)
        f = self._mapped.get(key)
        if f is None:
            base = self._fn[kind]
            mapped = base.map(count, [True, False, True], [False]) if kind == "rollout" else base.map(count)
            f = self._mapped[key] = BufferedFunction(mapped)
        return f(*args)

    def unpack(self, theta):
        """x0 [NX], neighbour predictions [N+1, NX K], parameters [N, 2K+3], beta, P [NX, NX] from theta."""
        lay, N, K, nx = self.layout, self.N, self.K, self.nx
        theta = np.asarray(theta, float)
        off = nx + lay.n_nb
        nb = theta[nx:off].reshape(N + 1, nx * K)
        par = theta[off:off + lay.n_p].reshape(N, lay.n_params)
        off += lay.n_p
        P = theta[off + 1:off + 1 + nx * nx].reshape(nx, nx).T   # column-major in theta
        return theta[:nx], nb, par, float(theta[off]), P

    def context(self, theta) -> Context:
        """Everything about theta that repeated evaluations reuse (built once per solve)."""
        x0, nb, par, beta, P = self.unpack(theta)
        return Context(np.ascontiguousarray(theta, float), np.ascontiguousarray(x0), np.ascontiguousarray(nb),
                       np.ascontiguousarray(par), beta, np.ascontiguousarray(P), np.ascontiguousarray(P + P.T))

    def _buffers(self, S: int, order: int, weighted: bool = False):
        """Preallocated inputs and outputs of the kernel for (S, order) and their argument struct
        (every field but the context's, which :meth:`_eval` sets per call).  ``weighted`` (order
        2): H is the one Lagrangian Hessian [2N, 2N] and the scenario weights [S] come last."""
        key = (S, order, weighted)
        hit = self._bufs.get(key)
        if hit is None:
            N, m = self.N, self.nu * self.N
            arrays = [np.zeros(m), np.zeros((S, m)), np.zeros(S), np.zeros((S, N + 1, self.nx))]
            arrays += [np.zeros((S, m)), np.zeros((S, m))] if order else [self._none, self._none]
            arrays += [np.zeros((m, m)) if weighted else np.zeros((S, m, m))] if order == 2 else [self._none]
            s_in, a_in, J, X, gs, ga, H = (a.ctypes.data for a in arrays)
            args = EvalArgs(S=S, N=N, order=order, s=s_in, A=a_in, Q=self.Q.ctypes.data, Rs=self.R_s.ctypes.data,
                            Ra=self.R_a.ctypes.data, L0=self._L0.ctypes.data, T=self.T, J=J, X=X, dJds=gs, dJda=ga,
                            H=H, work=self._work.ctypes.data, iwork=self._iwork.ctypes.data)
            if weighted:
                arrays.append(np.zeros(S))
                args.mu = arrays[-1].ctypes.data
            hit = self._bufs[key] = (arrays, args, ctypes.byref(args))
        return hit

    def _eval(self, s, A, ctx, order: int, mu=None) -> dict:
        """The compiled kernel: order 0 (J, X), 1 (+ gradients), 2 (+ Hessians, or with weights
        mu [S] the Lagrangian Hessian); fresh arrays."""
        S = A.shape[0]
        arrays, args, ref = self._buffers(S, order, mu is not None)
        s_in, a_in, J, X, gs, ga, H = arrays[:7]
        s_in[...] = s
        a_in[...] = A
        if mu is not None:
            arrays[7][...] = mu
        # Addresses cached per buffer and per context: ndarray.ctypes costs ~2 us per access.
        args.x0, args.nb, args.par, args.beta, args.P, args.P2 = ctx.ptr
        rc = self._kernel(ref)
        if rc:
            raise RuntimeError("the compiled DRMPC evaluation kernel failed")
        out = {"J": J.copy(), "X": X.copy()}
        if order:
            out["dJ_ds"], out["dJ_da"] = gs.copy(), ga.copy()
        if order == 2:
            out["H"] = H.copy()          # symmetric by construction (upper triangle mirrored)
        return out

    def ascend(self, s, U, J, G, ctx, box, *, steps: int, min_gain: float, first_step: float, grow: float,
               tau_min: float, tau_max: float, shrink: float) -> tuple[np.ndarray, np.ndarray]:
        """The compiled multi-start ascent (``drmpc_ascent``; :meth:`solvers.drmpc.game.LocalGame._ascent`
        is its reference and documents the iteration): starts U [2N, K] with costs J [K] and
        gradients G [2N, K] at defence s -> end points [2N, K] and their costs [K] (fresh arrays)."""
        (s_in, _, _, _, _, _, _), args, _ = self._buffers(1, 1)
        s_in[...] = s
        args.x0, args.nb, args.par, args.beta, args.P, args.P2 = ctx.ptr
        Uc, Gc = np.ascontiguousarray(U.T, float), np.ascontiguousarray(G.T, float)    # [K, 2N] start-major
        Jc = np.array(J, float)
        box = np.ascontiguousarray(box, float)
        d = np.empty(U.shape[0])
        aa = AscentArgs(ev=ctypes.addressof(args), K=U.shape[1], steps=steps, U=Uc.ctypes.data, J=Jc.ctypes.data,
                        G=Gc.ctypes.data, box=box.ctypes.data, min_gain=min_gain, first_step=first_step, grow=grow,
                        tau_min=tau_min, tau_max=tau_max, shrink=shrink, d=d.ctypes.data)
        if self._ascent_kernel(ctypes.byref(aa)):
            raise RuntimeError("the compiled DRMPC ascent kernel failed")
        return Uc.T.copy(), Jc

    def costs(self, s, A, theta) -> tuple[np.ndarray, np.ndarray]:
        """J [S] and the predicted states X [S, N+1, 4] of the scenarios A [S, 2N] at defence s.

        ``theta`` may be a :class:`Context` of it (faster when evaluating repeatedly)."""
        S, N = A.shape[0], self.N
        ctx = theta if isinstance(theta, Context) else self.context(theta)
        if self.kernel == "c":
            out = self._eval(s, A, ctx, 0)
            return out["J"], out["X"]
        # A copy: BufferedFunction outputs are overwritten by the next call (and a caller keeps X).
        X = self._call("rollout", S, s, A, ctx.theta)[0].reshape(S, N + 1, self.nx).copy()
        xn = np.concatenate([X[:, :N], ctx.tiles(S)[3]], axis=2)                    # [S, N, n]
        sk, ak = np.asarray(s, float).reshape(N, self.nu), A.reshape(S, N, self.nu)
        xq = (xn @ self.Q * xn).sum(axis=(1, 2))
        aq = (ak @ self.R_a * ak).sum(axis=(1, 2))
        J = self.T * (xq + float((sk @ self.R_s * sk).sum()) - ctx.beta * aq) + ((X[:, N] @ ctx.P) * X[:, N]).sum(axis=1)
        return J, X

    def derivatives(self, s, A, theta, *, second: bool = True, known=None) -> dict:
        """J [S], X [S, N+1, 4], dJ/ds and dJ/da [S, 2N], (``second``) exact Hessians d2J/ds2 [S, 2N, 2N].

        ``theta`` may be a :class:`Context`; ``known`` = ``costs(s, A, theta)`` if already
        computed (used by the reference path only: the kernel recomputes the rollout anyway)."""
        S, N, K = A.shape[0], self.N, self.K
        ctx = theta if isinstance(theta, Context) else self.context(theta)
        if self.kernel == "c":
            return self._eval(s, A, ctx, 2 if second else 1)
        nb, beta, P = ctx.nb, ctx.beta, ctx.P
        nx, nu = self.nx, self.nu
        nz = nx + nu
        J, X = known if known is not None else self.costs(s, A, ctx)
        sk, ak = np.asarray(s, float).reshape(N, nu), A.reshape(S, N, nu)
        v = sk[None] + beta * ak                                                    # [S, N, NU]
        nb0, nb1, par_tiled, _ = ctx.tiles(S)
        out = self._call("second" if second else "first", S * N, X[:, :N], v, nb0, nb1, par_tiled)
        # Mapped outputs: horizontally concatenated column-major blocks, one per (scenario, step),
        # so a C-order reshape gives each block transposed.
        At = out[1].reshape(S, N, nx, nx)                                            # [S, N, NX, NX] = A_k^T
        Bt = out[2].reshape(S, N, nu, nx)                                            # [S, N, NU, NX] = B_k^T
        # Lifted linearisation over the stacked states x_1..x_N: (I - Alift) dX = Blift ds, with
        # A_k on the block sub-diagonal and B_k on the block diagonal; two solves with it replace
        # the step-by-step recursions (costates lambda_k, then sensitivities S_k).
        n4 = nx * N
        I_A = np.broadcast_to(np.eye(n4), (S, n4, n4)).copy()
        r, c = self._sub_rows, self._sub_cols
        I_A[:, r, c] = -At[:, 1:].transpose(0, 1, 3, 2).reshape(S, -1)
        Blift = np.zeros((S, n4, nu * N))
        Blift[:, self._diag_rows, self._diag_cols] = Bt.transpose(0, 1, 3, 2).reshape(S, -1)
        xn = np.concatenate([X[:, :N], np.broadcast_to(nb[None, :N], (S, N, nx * K))], axis=2)
        g = np.empty((S, N, nx))                                                     # dJ/dx_1..x_N (explicit)
        g[:, :N - 1] = (2 * self.T) * (xn[:, 1:] @ self.Q[:, :nx])
        g[:, N - 1] = X[:, N] @ (P + P.T)
        lam = np.linalg.solve(I_A.transpose(0, 2, 1), g.reshape(S, n4, 1))[..., 0].reshape(S, N, nx)  # lambda_1..N
        BtL = (Bt @ lam[..., None])[..., 0]                                          # [S, N, NU]
        res = {"J": J, "X": X,
               "dJ_ds": (BtL + (2 * self.T) * (sk @ self.R_s)[None]).reshape(S, nu * N),
               "dJ_da": (beta * BtL - (2 * self.T * beta) * (ak @ self.R_a)).reshape(S, nu * N)}
        if not second:
            return res
        Sx = np.linalg.solve(I_A, Blift)                                             # [S, NX N, NU N]: S_1..S_N
        D = out[3].reshape(S, N, nx, nz * nz)                                        # column c = vec(Hess F_c)
        L = self._L0 + (lam[:, :, None, :] @ D).reshape(S, N, nz, nz)                # [S, N, nz, nz] (symmetric)
        Lxx = np.zeros((S, n4, n4))
        Lxx[:, self._bd4_rows, self._bd4_cols] = L[:, :, :nx, :nx].reshape(S, -1)
        Lxv = np.zeros((S, n4, nu * N))
        Lxv[:, self._diag_rows, self._diag_cols] = L[:, :, :nx, nx:].reshape(S, -1)
        Sp = np.zeros((S, n4, nu * N))                                              # S_0..S_{N-1}
        Sp[:, nx:] = Sx[:, :-nx]
        SpT = Sp.transpose(0, 2, 1)
        cross = SpT @ Lxv
        H = SpT @ Lxx @ Sp + cross + cross.transpose(0, 2, 1)
        H[:, self._bd2_rows, self._bd2_cols] += L[:, :, nx:, nx:].reshape(S, -1)
        SN = Sx[:, -nx:]
        H += SN.transpose(0, 2, 1) @ (P + P.T) @ SN
        res["H"] = 0.5 * (H + H.transpose(0, 2, 1))
        return res


class _QPData:
    r"""The QP of one SQP solve over S scenarios in :math:`z = (\delta, \tau)` (module docstring),
    its arrays allocated once and refilled per iteration."""

    def __init__(self, n: int, S: int, qp: DenseQP):
        self.n, self.qp = n, qp
        self.H = np.zeros((n + 1, n + 1))
        self.H[n, n] = TAU_WEIGHT
        self.g = np.zeros(n + 1)
        self.g[n] = 1.0
        self.A = np.empty((S, n + 1))
        self.A[:, n] = -1.0
        self.lba = np.full(S, -np.inf)
        self.lbx, self.ubx = np.empty(n + 1), np.empty(n + 1)

    def step(self, H, J, Gs, phi, s, lb, ub, scale, tol):
        """(delta, |multipliers|, tau, predicted decrease) of the QP at s, or None if no QP
        solver returns a feasible point.  A DAQP answer that predicts an increase (delta = 0
        predicts none), or one about to certify convergence, is checked against the QP's
        optimality conditions and redone by QRQP if they fail."""
        n, qp = self.n, self.qp
        self.H[:n, :n] = H
        self.A[:, :n] = Gs
        big = 1e3 * scale   # tau is bounded only to keep the QP's box finite
        np.subtract(lb, s, out=self.lbx[:n])
        np.subtract(ub, s, out=self.ubx[:n])
        self.lbx[n], self.ubx[n] = -big, big
        args = (self.H, self.g, self.A, self.lba, phi - J, self.lbx, self.ubx)
        sol = qp.solve(*args)
        for attempt in ("daqp", "qrqp"):
            if sol is None:
                return None
            delta, lam = sol[0][:n], np.abs(sol[1])
            # The model's change, from delta (tau itself is only as exact as the QP tolerance).
            tau = float(np.max(J - phi + Gs @ delta))
            model_change = tau + 0.5 * float(delta @ H @ delta)
            decrease = max(-model_change, 0.0)
            doubtful = model_change > 1e-9 * scale or decrease <= tol * scale
            if attempt == "qrqp" or not doubtful or qp.kkt_residual(*args[:3], sol[0], sol[1], *args[3:]) <= 1e-7 * scale:
                break
            sol = qp.solve(*args, solver="qrqp")
        return delta, lam, tau, decrease


class EpigraphSQP:
    """SQP of :math:`\\min_s \\max_j J_i(s, a_j)` over the defence box (this module's docstring)."""

    def __init__(self, model: ScenarioModel):
        self.model = model
        self._qp: dict = {}

    @property
    def qp_fallbacks(self) -> int:
        """QRQP re-solves so far by this SQP's QP solvers."""
        return sum(q.fallbacks for q in self._qp.values())

    def qp(self, S: int) -> DenseQP:
        if S not in self._qp:
            self._qp[S] = DenseQP(self.model.nu * self.model.N + 1, S)
        return self._qp[S]

    def solve(self, s0, A, theta, lb, ub, *, max_iter: int, tol: float, mu0=None, gap_tol=(0.0, 0.0)) -> SQPSolution:
        r"""Minimise :math:`\max_j J_i(s, a_j)` over the box [lb, ub] from s0.

        ``mu0`` [S] (optional) warm-starts the scenario multipliers (those of a previous solve
        over the same scenarios, 0 for new ones); without it, or if it is all zero, the first
        iteration weights the worst scenario only.  Exact Hessians are evaluated only for the
        scenarios with a positive multiplier (the others do not enter :math:`H_\mu`).
        ``theta`` may be a :class:`Context` of it.  Stop when the QP predicts a decrease of at
        most ``max(tol * max(1, |phi|), a + r * max(phi, 0))`` with ``(a, r) = gap_tol`` (a game's
        share of its gap tolerance, :meth:`solvers.drmpc.game.LocalGame._epigraph_sqp`).
        """
        model = self.model
        A = np.atleast_2d(np.asarray(A, float))
        s = np.clip(np.asarray(s0, float), lb, ub)
        ctx = theta if isinstance(theta, Context) else model.context(theta)
        mu, known = self._initial_multipliers(s, A, ctx, mu0)
        d, H = self._evaluate(s, A, ctx, mu, known=known)
        qp = _QPData(model.nu * model.N, A.shape[0], self.qp(A.shape[0]))
        decrease, status, ok, it = np.inf, "Maximum_Iterations_Exceeded", False, 0
        for it in range(1, max_iter + 1):  # SQP iterations
            J, Gs = d["J"], d["dJ_ds"]
            if not (np.isfinite(J).all() and np.isfinite(Gs).all() and np.isfinite(H).all()):
                status = "Invalid_Number_Detected"
                break
            phi = float(J.max())
            scale = max(1.0, abs(phi))
            stop = max(tol * scale, gap_tol[0] + gap_tol[1] * max(phi, 0.0))
            step = qp.step(_convexify(H), J, Gs, phi, s, lb, ub, scale, stop / scale)
            if step is None:
                decrease, status = None, "QP_Failed"
                break
            delta, lam, tau, decrease = step
            if lam.sum() > 0:
                mu = lam / lam.sum()
            if decrease <= stop:
                ok, status = True, "Solve_Succeeded"
                break
            accepted = self._line_search(s, delta, tau, phi, A, ctx, mu, lb, ub)
            if accepted is None:
                ok = decrease <= 1e-6 * scale   # stalled at rounding level: acceptable
                status = "Solved_To_Acceptable_Level" if ok else "Line_Search_Failed"
                break
            s, d, H = accepted
        return SQPSolution(s=s, J=d["J"], dJ_da=d["dJ_da"], X=d["X"], iterations=it, decrease=decrease, ok=ok,
                           status=status, mu=mu)

    def _initial_multipliers(self, s, A, ctx, mu0):
        """(mu [S] summing to 1, known costs or None): mu0 if usable, else the worst scenario at s."""
        S = A.shape[0]
        if mu0 is not None and len(mu0) == S and np.all(np.isfinite(mu0)) and np.sum(np.maximum(mu0, 0)) > 0:
            mu = np.maximum(np.asarray(mu0, float), 0.0)
            return mu / mu.sum(), None
        known = self.model.costs(s, A, ctx)
        mu = np.zeros(S)
        mu[int(np.argmax(known[0]))] = 1.0
        return mu, known

    def _line_search(self, s, delta, tau, phi, A, ctx, mu, lb, ub):
        """Backtracking on phi (Armijo with the model's first-order change tau): (s, derivatives,
        Lagrangian Hessian) at the accepted point, or None.  The full step is evaluated with its
        derivatives at once (it is accepted in most iterations), shorter trials by their costs."""
        alpha = 1.0
        trial = np.clip(s + delta, lb, ub)
        d_full, H_full = self._evaluate(trial, A, ctx, mu)
        Jt, Xt = d_full["J"], d_full["X"]
        while float(Jt.max()) > phi + ARMIJO * alpha * min(tau, 0.0):
            alpha *= 0.5
            if alpha < MIN_STEP:
                return None
            trial = np.clip(s + alpha * delta, lb, ub)
            Jt, Xt = self.model.costs(trial, A, ctx)
        if alpha == 1.0:
            return trial, d_full, H_full
        return (trial, *self._evaluate(trial, A, ctx, mu, known=(Jt, Xt)))

    def _evaluate(self, s, A, ctx, mu, known=None):
        r"""Derivatives of every scenario at s and the Lagrangian Hessian :math:`\sum_j \mu_j H_j`
        (compiled: one kernel call, Hessians only where :math:`\mu_j > 0`, summed in C)."""
        model = self.model
        if model.kernel == "c":
            d = model._eval(s, A, ctx, 2, mu=mu)
            return d, d["H"]
        active = mu > 0
        n = A.shape[1]
        if active.all():
            d = model.derivatives(s, A, ctx, known=known)
            return d, (mu @ d["H"].reshape(len(mu), -1)).reshape(n, n)
        # Second order only where it is weighted; first order for the rest (~6x cheaper each).
        on, off = np.flatnonzero(active), np.flatnonzero(~active)
        k_on = k_off = None
        if known is not None:
            k_on, k_off = (known[0][on], known[1][on]), (known[0][off], known[1][off])
        d2 = model.derivatives(s, A[on], ctx, known=k_on)
        d1 = model.derivatives(s, A[off], ctx, second=False, known=k_off)
        d = {}
        for key in ("J", "X", "dJ_ds", "dJ_da"):
            v = np.empty((A.shape[0],) + d2[key].shape[1:])
            v[on], v[off] = d2[key], d1[key]
            d[key] = v
        return d, (mu[on] @ d2["H"].reshape(len(on), -1)).reshape(n, n)


@dataclass(frozen=True, eq=False)
class SQPSolution:
    """Result of :meth:`EpigraphSQP.solve`.

    Attributes
    ----------
    s : ndarray [2N]
        The last iterate (the solution if ``ok``).
    J : ndarray [S]
        :math:`J_i(s, a_j)`.
    dJ_da : ndarray [S, 2N]
        :math:`\nabla_{u_a} J_i(s, a_j)` (the ascent's first step from each scenario).
    X : ndarray [S, N+1, 4]
        The scenarios' predictions.
    iterations : int
        QPs solved.
    decrease : float
        The last QP's predicted decrease (>= 0): stationarity to that accuracy.
    ok : bool
    status : str
        ``"Solve_Succeeded"``, ``"Solved_To_Acceptable_Level"`` or why not.
    mu : ndarray [S]
        The scenario multipliers of the last QP (normalised to sum 1).
    """

    s: np.ndarray
    J: np.ndarray
    dJ_da: np.ndarray
    X: np.ndarray
    iterations: int
    decrease: float
    ok: bool
    status: str
    mu: np.ndarray


def _convexify(H: np.ndarray) -> np.ndarray:
    r"""H itself if positive definite; else H with each eigenvalue below the floor replaced by
    ``NEGATIVE_CURVATURE`` times its magnitude, floored at ``MIN_CURVATURE`` times
    :math:`\|H\|_\infty` (an upper bound of the largest; this module's docstring)."""
    # LAPACK directly: numpy.linalg's wrappers cost ~2x the 41 x 41 factorisation here.  Tried:
    # a shift ladder H + sigma I (cheaper per call) needed 1.5x the SQP iterations.
    _, info = lapack.dpotrf(H, lower=1, clean=0, overwrite_a=0)
    if info == 0:
        return H
    scale = max(float(np.abs(H).sum(axis=1).max()), 1.0)
    floor = MIN_CURVATURE * scale
    # Only the eigenpairs below the floor (typically one to three, 2-40 % of the largest in
    # magnitude): ~3x cheaper than the full decomposition, and the same matrix.
    w, V, found, _, info = lapack.dsyevx(H, compute_v=1, range="V", vl=-2.0 * scale, vu=floor, lower=1)
    if info != 0:
        w, V = np.linalg.eigh(H)
        found = int(np.sum(w < floor))
    w, V = w[:found], V[:, :found]
    return H + (V * (np.maximum(NEGATIVE_CURVATURE * np.abs(w), floor) - w)) @ V.T
