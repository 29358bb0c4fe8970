r"""The compiled path of the reproduction: the same prediction step and plant step as
:class:`studies.reproduce.port.NumpyPass`, written once per robot as CasADi SX functions,
mapped over the team (``Function.map``, serial) inside an MX function whose gathers are the
script's index sets (:func:`studies.reproduce.port.layout`), generated as C by
:class:`casadi.CodeGenerator` and compiled by :func:`workbench.native.compile_library`.

Without a C compiler the same MX functions are evaluated by CasADi's virtual machine, and the
manifest says so.  Sums run in CasADi's order, not numpy's: the compiled path is held to 1e-6
against the records, the reference path to 1e-8.

Per robot (column-major vectors, as CasADi stores matrices): actor W 2x12 -> 24, critic W
12x12 -> 144, Jacobian blocks 4x4 -> 16, 4x2 -> 8, P_i -> 16.
"""

from __future__ import annotations

import threading

import casadi as ca
import numpy as np

from . import port

#: Built functions per (team size, DesiredF, P) and thread (the work buffers are not shared).
_CACHE: dict = {}
#: Most entries kept in the cache (a long-lived process reproducing many teams).
CACHE_SIZE = 16
_LOCK = threading.Lock()


def _wrap(th):
    return ca.if_else(th > np.pi, th - 2 * np.pi, ca.if_else(th < -np.pi, th + 2 * np.pi, th))


def _robot_functions():
    """The per-robot SX pieces (see the module docstring)."""
    tau, SX = port.TAU, ca.SX
    z, ps, pe, ps2, ps4 = SX.sym("z", 12), SX.sym("q", 4), SX.sym("e", 4), SX.sym("q2", 4), SX.sym("q4", 4)
    wa, ba, wc, bc = SX.sym("Wa", 24), SX.sym("ba", 2), SX.sym("Wc", 144), SX.sym("bc", 12)
    Wa, Wc = ca.reshape(wa, 2, 12), ca.reshape(wc, 12, 12)
    tc = ca.tanh(z / port.INPUT_SCALE)
    u = ca.mtimes(Wa, tc) + ba
    v = ps[3] + tau * u[0]
    q1 = ca.vertcat(ps[0] + tau * v * ca.cos(ps[2]), ps[1] + tau * v * ca.sin(ps[2]), _wrap(ps[2] + tau * u[1]), v)
    lam0 = ca.mtimes(Wc, tc) + bc
    # sys_process_four(e, u, q, q2, q4): the script's hand-written model, term by term
    d2, d4, v2, v4, u2 = ps2[2] - ps[2], ps4[2] - ps[2], ps2[3], ps4[3], u[1]
    vr = port.V_REF
    s1 = ca.vertcat(
        ca.horzcat(1, tau * u2, -tau * ca.sin(pe[2]) * vr - tau * ca.sin(d2) * v2 - tau * ca.sin(d4) * v4, 2 * tau),
        ca.horzcat(-tau * u2, 1, tau * ca.cos(pe[2]) * vr + tau * ca.cos(d2) * v2 + tau * ca.cos(d4) * v4, 0),
        ca.horzcat(0, 0, 1, 0), ca.horzcat(0, 0, 0, 1))
    c1 = ca.vertcat(ca.horzcat(0, pe[1] * tau), ca.horzcat(0, -pe[0] * tau), ca.horzcat(0, -tau),
                    ca.horzcat(-tau, 0))

    def partner(d, vv):
        return ca.vertcat(ca.horzcat(0, 0, tau * ca.sin(d) * vv, -tau * ca.cos(d)),
                          ca.horzcat(0, 0, -tau * ca.cos(d) * vv, -tau * ca.sin(d)), SX.zeros(2, 4))

    vec = lambda m: ca.reshape(m, m.numel(), 1)  # noqa: E731
    act = ca.Function("dlpc_act", [z, ps, pe, ps2, ps4, wa, ba, wc, bc],
                      [u, q1, tc, lam0, vec(s1), vec(c1), vec(partner(d2, v2)), vec(partner(d4, v4))])
    plant = ca.Function("dlpc_act_plant", [z, ps, wa, ba], [u, q1])

    # errors: T(th) (A (qp - q) + o1) + T(th) (B (qq - q) + o2) + C (r - q)
    q, qp, qq, r = SX.sym("q", 4), SX.sym("qp", 4), SX.sym("qq", 4), SX.sym("r", 4)
    A, B, C, o1, o2 = (SX.sym(n, 4) for n in ("A", "B", "C", "o1", "o2"))

    def rot(th, w):
        c, s = ca.cos(th), ca.sin(th)
        return ca.vertcat(c * w[0] + s * w[1], -s * w[0] + c * w[1], w[2], w[3])

    e = rot(q[2], A * (qp - q) + o1) + rot(q[2], B * (qq - q) + o2) + C * (r - q)
    err = ca.Function("dlpc_err", [q, qp, qq, r, A, B, C, o1, o2], [e])

    # predicted costate: the critic, or the terminal costate [2 P e; 0; 0] at the horizon's end
    z1, e1, p, term = SX.sym("z1", 12), SX.sym("e1", 4), SX.sym("P", 16), SX.sym("term")
    net = ca.mtimes(Wc, ca.tanh(z1 / port.INPUT_SCALE)) + bc
    terminal = ca.vertcat(2 * ca.mtimes(ca.reshape(p, 4, 4), e1), SX.zeros(8))
    lam = ca.Function("dlpc_lam", [z1, e1, wc, bc, p, term], [ca.if_else(term, terminal, net)])

    # the updates
    own, la, lb = SX.sym("own", 4), SX.sym("la", 4), SX.sym("lb", 4)
    J1, Jc, J12, J14, Ja, Jb, J1a, J1b = (SX.sym(n, 16 if n != "Jc" else 8)
                                          for n in ("J1", "Jc", "J12", "J14", "Ja", "Jb", "J1a", "J1b"))
    u_, tc_, lam0_ = SX.sym("u", 2), SX.sym("tc", 12), SX.sym("lam0", 12)
    m4 = lambda x: ca.reshape(x, 4, 4).T  # noqa: E731  (a block of J^T)
    G = ca.reshape(Jc, 4, 2).T
    d_a = 2 * port.R_DIAG * u_ + port.GAMMA * (ca.mtimes(G, own) + ca.mtimes(G, la) + ca.mtimes(G, lb))
    Z = SX.zeros(4, 4)
    J = ca.vertcat(ca.horzcat(m4(J1), m4(Ja), m4(Jb)), ca.horzcat(m4(J12), m4(J1a), Z),
                   ca.horzcat(m4(J14), Z, m4(J1b)))
    target = 2 * port.Q_DIAG * z + port.GAMMA * ca.mtimes(J, ca.vertcat(own, la, lb))
    d_c = lam0_ - target
    Wa1 = Wa - port.LR_ACTOR * ca.mtimes(d_a, tc_.T)
    Wc1 = Wc - port.LR_CRITIC * ca.mtimes(d_c, tc_.T)
    upd = ca.Function("dlpc_update", [u_, tc_, z, lam0_, own, la, lb, J1, Jc, J12, J14, Ja, Jb, J1a, J1b,
                                      wa, ba, wc, bc],
                      [vec(Wa1), ba - port.LR_ACTOR * d_a, vec(Wc1), bc - port.LR_CRITIC * d_c])
    r0 = SX.sym("r", 4)
    ref = ca.Function("dlpc_ref", [r0], [ca.vertcat(r0[0] + tau * vr * ca.cos(r0[2]),
                                                    r0[1] + tau * vr * ca.sin(r0[2]),
                                                    _wrap(r0[2] + tau * port.W_REF), vr)])
    return act, plant, err, lam, upd, ref


def team_functions(desired_f: np.ndarray, P: np.ndarray):
    """The MX functions ``dlpc_learn`` (one prediction step and the weight updates) and
    ``dlpc_plant`` (the plant step) for the team of ``desired_f``'s size.

    ``dlpc_learn(Q [4,M], E [4,M], r [4], Wa [24,M], ba [2,M], Wc [144,M], bc [12,M], term)
    -> (Q+, E+, r+, Wa+, ba+, Wc+, bc+)``; ``dlpc_plant(Q, E, r, Wa, ba) -> (u, Q+, E+, r+)``.
    The index sets and the error layouts are constants of the functions."""
    M = desired_f.shape[1] // 2 + 1
    lay = port.layout(M)
    act, plant, err, lam, upd, ref = _robot_functions()
    mp = lambda f: f.map(M, "serial")  # noqa: E731
    act_m, plant_m, err_m, lam_m, upd_m = mp(act), mp(plant), mp(err), mp(lam), mp(upd)
    MX = ca.MX
    Q, E, r = MX.sym("Q", 4, M), MX.sym("E", 4, M), MX.sym("r", 4)
    Wa, ba, Wc, bc, term = MX.sym("Wa", 24, M), MX.sym("ba", 2, M), MX.sym("Wc", 144, M), MX.sym("bc", 12, M), \
        MX.sym("term")

    def cols(X, idx):
        return X[:, [int(i) for i in idx]]

    def nbh(X):
        return ca.vertcat(*(cols(X, lay.nb[:, s]) for s in range(3)))

    def layout_args(el):
        return [ca.DM(np.asarray(getattr(el, k), float).T) for k in ("A", "B", "C", "o1", "o2")]

    def errors(Q1, r1, el):
        ext = ca.horzcat(Q1, r1)
        return err_m(Q1, cols(ext, el.p), cols(ext, el.q), ca.repmat(r1, 1, M), *layout_args(el))

    def flat_rows(X, rows_of, base):
        """X[base + j, col] for j = 0..3 per robot, gathered from X's column-major storage."""
        n = X.size1()
        idx = [[int(c) * n + int(b) + j for c, b in zip(rows_of, base)] for j in range(4)]
        flat = ca.reshape(X, X.numel(), 1)
        return ca.vertcat(*(ca.reshape(flat[row], 1, M) for row in idx))

    def blocks(X, robots, offset):
        """16-row blocks X[16 offset_i : 16 offset_i + 16, robots_i] of a (32, M) stack."""
        flat = ca.reshape(X, X.numel(), 1)
        n = X.size1()
        return ca.vertcat(*(ca.reshape(flat[[int(c) * n + 16 * int(o) + j for c, o in zip(robots, offset)]], 1, M)
                            for j in range(16)))

    z = nbh(E)
    u, Q1, tc, lam0, s1, c1, s12, s14 = act_m(z, Q, E, cols(Q, lay.jac[:, 0]), cols(Q, lay.jac[:, 1]),
                                              Wa, ba, Wc, bc)
    r1 = ref(r)
    E1 = errors(Q1, r1, port.error_layout(desired_f, "learn"))
    Pm = ca.DM(np.transpose(np.asarray(P, float), (0, 2, 1)).reshape(M, 16).T)  # column-major per robot
    lam1 = lam_m(nbh(E1), E1, Wc, bc, Pm, ca.repmat(term, 1, M))  # [12, M]
    a, b = lay.lam_rob[:, 0], lay.lam_rob[:, 1]
    own = lam1[0:4, :]
    la = flat_rows(lam1, a, 4 * lay.lam_slot[:, 0])
    lb = flat_rows(lam1, b, 4 * lay.lam_slot[:, 1])
    part = ca.vertcat(s12, s14)  # [32, M]
    ja, jb = blocks(part, a, lay.jac_kind[:, 0]), blocks(part, b, lay.jac_kind[:, 1])
    Wa1, ba1, Wc1, bc1 = upd_m(u, tc, z, lam0, own, la, lb, s1, c1, s12, s14, ja, jb, cols(s1, a), cols(s1, b),
                               Wa, ba, Wc, bc)
    learn = ca.Function("dlpc_learn", [Q, E, r, Wa, ba, Wc, bc, term], [Q1, E1, r1, Wa1, ba1, Wc1, bc1])
    uP, QP = plant_m(z, Q, Wa, ba)
    rP = ref(r)
    EP = errors(QP, rP, port.error_layout(desired_f, "plant"))
    plant_fn = ca.Function("dlpc_plant", [Q, E, r, Wa, ba], [uP, QP, EP, rP])
    return learn, plant_fn


def c_source(learn, plant_fn) -> str:
    """The generated C of both functions (CasADi's standard calling interface)."""
    cg = ca.CodeGenerator("dlpc_gen", {"with_header": False, "casadi_real": "double"})
    cg.add(learn)
    cg.add(plant_fn)
    return cg.dump()


def _to_cas(w: port.Weights):
    """Weights in CasADi's layout: each robot's matrices column-major, robots as columns
    ([M, 12, 2] C order is the (24, M) column-major matrix of the actor weights)."""
    return (np.ascontiguousarray(np.transpose(w.Wa, (0, 2, 1))), np.ascontiguousarray(w.ba),
            np.ascontiguousarray(np.transpose(w.Wc, (0, 2, 1))), np.ascontiguousarray(w.bc))


class CompiledPass:
    """:class:`port.NumpyPass`'s interface on the generated functions on CasADi's virtual
    machine (``Function`` objects) -- the fallback without a C compiler."""

    def __init__(self, learn, plant_fn, M: int):
        self.learn, self.plant_fn, self.M = learn, plant_fn, M

    def predict(self, q, e, r, w: port.Weights, terminal: bool):
        M = self.M
        Wa, ba, Wc, bc = _to_cas(w)
        out = self.learn(q.T, e.T, r, Wa.reshape(M, 24).T, ba.T, Wc.reshape(M, 144).T, bc.T,
                         1.0 if terminal else 0.0)
        Q1, E1, r1, Wa, ba, Wc, bc = (np.asarray(o) for o in out)
        w.Wa[...] = Wa.T.reshape(M, 12, 2).transpose(0, 2, 1)
        w.ba[...] = ba.T
        w.Wc[...] = Wc.T.reshape(M, 12, 12).transpose(0, 2, 1)
        w.bc[...] = bc.T
        return Q1.T.copy(), E1.T.copy(), r1.ravel().copy()

    def plant_step(self, q, e, r, w: port.Weights):
        M = self.M
        Wa, ba, _, _ = _to_cas(w)
        u, Q1, E1, r1 = (np.asarray(o) for o in self.plant_fn(q.T, e.T, r, Wa.reshape(M, 24).T, ba.T))
        return u.T.copy(), Q1.T.copy(), E1.T.copy(), r1.ravel().copy()


class _CFunction:
    """One generated function called through its C interface (``name(arg, res, iw, w, mem)``)
    on numpy buffers: a dense (n, M) CasADi matrix is the C-ordered [M, n] array."""

    def __init__(self, lib, name: str):
        import ctypes

        ll = ctypes.c_longlong  # CasADi's default casadi_int
        sizes = [ll() for _ in range(4)]
        work = getattr(lib, f"{name}_work")
        work.argtypes = [ctypes.POINTER(ll)] * 4
        work.restype = ctypes.c_int
        if work(*(ctypes.byref(x) for x in sizes)) != 0:
            raise RuntimeError(f"{name}_work failed")
        self.fn = getattr(lib, name)
        self.fn.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int]
        self.fn.restype = ctypes.c_int
        n_arg, n_res, n_iw, n_w = (int(x.value) for x in sizes)
        self.arg = (ctypes.c_void_p * max(n_arg, 1))()
        self.res = (ctypes.c_void_p * max(n_res, 1))()
        self.iw = np.zeros(max(n_iw, 1), dtype=np.int64)
        self.w = np.zeros(max(n_w, 1))
        self.name = name

    def __call__(self, inputs, outputs):
        for i, a in enumerate(inputs):
            self.arg[i] = a.ctypes.data
        for i, a in enumerate(outputs):
            self.res[i] = a.ctypes.data
        if self.fn(self.arg, self.res, self.iw.ctypes.data, self.w.ctypes.data, 0) != 0:
            raise RuntimeError(f"{self.name} failed")


class CPass:
    """:class:`port.NumpyPass`'s interface on the compiled library (one per thread: the work
    buffers are reused)."""

    def __init__(self, lib_path, M: int):
        import ctypes

        lib = ctypes.CDLL(str(lib_path))
        self.learn, self.plant_fn, self.M = _CFunction(lib, "dlpc_learn"), _CFunction(lib, "dlpc_plant"), M
        self._lib = lib

    def predict(self, q, e, r, w: port.Weights, terminal: bool):
        M = self.M
        Wa, ba, Wc, bc = _to_cas(w)
        q1, e1, r1 = np.empty((M, 4)), np.empty((M, 4)), np.empty(4)
        Wa1, ba1, Wc1, bc1 = np.empty_like(Wa), np.empty_like(ba), np.empty_like(Wc), np.empty_like(bc)
        term = np.array([1.0 if terminal else 0.0])
        self.learn([np.ascontiguousarray(q), np.ascontiguousarray(e), np.ascontiguousarray(r), Wa, ba, Wc, bc, term],
                   [q1, e1, r1, Wa1, ba1, Wc1, bc1])
        w.Wa[...] = Wa1.transpose(0, 2, 1)
        w.ba[...] = ba1
        w.Wc[...] = Wc1.transpose(0, 2, 1)
        w.bc[...] = bc1
        return q1, e1, r1

    def plant_step(self, q, e, r, w: port.Weights):
        M = self.M
        Wa, ba, _, _ = _to_cas(w)
        u, q1, e1, r1 = np.empty((M, 2)), np.empty((M, 4)), np.empty((M, 4)), np.empty(4)
        self.plant_fn([np.ascontiguousarray(q), np.ascontiguousarray(e), np.ascontiguousarray(r), Wa, ba],
                      [u, q1, e1, r1])
        return u, q1, e1, r1


def build(desired_f: np.ndarray, P: np.ndarray):
    """``(stepper, used, note)``: the compiled pass for this team (``used`` = ``"c"``), or the
    same functions on CasADi's virtual machine (``"casadi"``) with the reason C is missing."""
    from workbench import native

    M = desired_f.shape[1] // 2 + 1
    key = (M, np.asarray(desired_f, float).tobytes(), np.asarray(P, float).tobytes(), threading.get_ident())
    with _LOCK:
        hit = _CACHE.get(key)
    if hit is not None:
        return hit
    learn, plant_fn = team_functions(desired_f, P)
    try:
        lib = native.compile_library(c_source(learn, plant_fn), prefix="dlpc")
        hit = (CPass(lib, M), "c", "")
    except (native.CompilerUnavailable, RuntimeError, OSError) as exc:
        hit = (CompiledPass(learn, plant_fn, M), "casadi", f"compiled path without C ({exc}); CasADi's virtual "
                                                          f"machine evaluates the same functions")
    with _LOCK:
        if len(_CACHE) >= CACHE_SIZE:
            _CACHE.clear()
        _CACHE[key] = hit
    return hit
