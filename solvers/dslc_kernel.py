r"""Compiled C kernel of the DSLC / DRHRL learner (private to :mod:`solvers.dslc`).

The numpy learner in :mod:`solvers.dslc` is the reference; this module is an optional
accelerated path that computes the same learning pass (same update laws, same order of
updates, same clipping, same NaN propagation) in C, and the deployment act.  Numbers agree
with the numpy path up to floating-point reassociation (the neighbour scatter-add, the critic
value J of the act) and the last bits of sin, cos and tanh (libm or glibc's libmvec against
numpy's own SIMD functions); the tests check 1e-12 on the weights after three passes.

Why C: a pass of N horizon steps is some fifty numpy calls per step on small [M, <= 36]
arrays, so for large teams the numpy path is bound by per-call overhead and memory traffic.
Why this layout: a scalar loop over robots is bound by the latency of its long sequential
sums (TD error, critic gradient: 36 terms per robot) and by libm's sin and cos.  The pass therefore runs on blocks of ``BLOCK`` = 8 robots, one SIMD vector
per quantity with lane r = robot r of the block ("vertical" SIMD, GCC generic vectors): each
lane does the scalar code's operations in the scalar code's order, so a lane is bit-identical
to the scalar loop while 8 robots share each dependency chain; the error model is evaluated a
block at a time, with libmvec's vector sin and cos where available.  ``workbench bench``
times the paths side by side.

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

Supported configuration (anything else falls back to numpy): the value critic with
``quadratic`` features, or the costate critic (``dslc_cpass``: tanh or linear features, biases
or not, the Euler step and its Jacobians generated from :func:`solvers.dslc_symbolic.costate_step_function`
like the model); actor and attacker features ``tanh`` or ``linear``; ``prediction="model"``
with ``integrator="euler"``; both terminals; neighbourhood dimension up to :data:`MAX_N`.
The costate pass always computes its tanh features in C (libmvec's vector tanh where the
library has it, else libm's).
If no compiler is available or every build fails, :class:`KernelUnavailable` is raised with
the reason and :mod:`solvers.dslc` falls back.
"""

from __future__ import annotations

import ctypes
import hashlib
from pathlib import Path

import numpy as np

from workbench import native

from .dslc_symbolic import costate_step_function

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


#: Largest neighbourhood dimension built (the step keeps n (n + 1) / 2 vectors on the stack).
MAX_N = 64

_MEMO: dict[str, "Kernel | str"] = {}   # built kernels, and the reason of failed builds


def _model_function(model):
    """(x_N, u, p) -> (xdot [NX], g [NX, NU] column-major) of the error model, as ``dslc_model``."""
    import casadi as ca

    n, nx, nu = model.state_dim, model.nx, model.nu
    xn, u, p = ca.SX.sym("x_N", n), ca.SX.sym("u", nu), ca.SX.sym("p", model.n_params)
    return ca.Function("dslc_model", [xn, u, p],
                       [model.dynamics(xn, u, p), ca.reshape(model.input_matrix(xn, p), nx * nu, 1)])


def _costate_function(model):
    """(x_N, u, p, T) -> (x^+ [NX], A [NX, n], B [NX, NU]) of one Euler step, as ``costate_step``:
    :func:`solvers.dslc_symbolic.costate_step_function`, the reference path's own Function."""
    return costate_step_function(model, "model")


def _model_source(model) -> str:
    """CasADi-generated C of :func:`_model_function` and :func:`_costate_function` (called robot
    by robot)."""
    import casadi as ca

    cg = ca.CodeGenerator("dslc_model_gen", {"with_header": False, "casadi_real": "double",
                                             "casadi_int": "long long int"})
    cg.add(_model_function(model))
    cg.add(_costate_function(model))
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
    """C of the error model for the B robots of a block as ``dslc_vmodel`` (generic vectors),
    and of the costate learner's Euler step with its Jacobians as ``dslc_vcostate``.

    Emitted from the instruction lists of the same CasADi Functions as :func:`_model_source`
    (walked by :func:`workbench.replay.instructions`, the walker of the numpy replay too),
    one vector statement per SX instruction, so every lane computes the scalar code's
    operations; identical instructions (the SX graph repeats e.g. ``cos(x_2)`` 11 times) are
    emitted once.  Raises ``NotImplementedError`` for an operation it does not know (the
    kernel then calls the CasADi code robot by robot).
    """
    return _block_source(_model_function(model), "dslc_vmodel") + _block_source(_costate_function(model), "dslc_vcostate")


def _block_source(fun, name: str) -> str:
    """One Function as a block function ``name(in0.., out0..)`` on generic vectors of B lanes."""
    from workbench.replay import instructions

    if any(fun.nnz_out(i) != fun.numel_out(i) for i in range(fun.n_out())):
        raise NotImplementedError("sparse model outputs")
    slot: dict[int, str] = {}      # work slot -> variable holding its current value
    seen: dict[tuple, str] = {}    # value number -> variable
    body = []
    for i, ins in enumerate(instructions(fun)):
        op, arg, out = ins.op, ins.arg, ins.out
        if op == "OP_OUTPUT":
            body.append(f"    ST(out{out[0]} + {out[1]} * B, {slot[arg[0]]});")
            continue
        if op == "OP_CONST":
            value = ins.value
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
    args = [f"const double* in{i}" for i in range(fun.n_in())] + [f"double* out{i}" for i in range(fun.n_out())]
    return f"static inline void {name}({', '.join(args)}) {{\n" + "\n".join(body) + "\n}\n"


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


class WorkspaceStruct(ctypes.Structure):
    """``dslc_ws`` of ``dslc_kernel.c`` (the same fields, in order; its size is checked at load)."""

    _p, _ll = ctypes.c_void_p, ctypes.c_longlong
    _fields_ = [("x", _p * 2), ("xn", _p * 2), ("phic", _p), ("th", _p), ("nb", _p), ("mask", _p), ("par", _p),
                ("Wc", _p), ("Ws", _p), ("Wa", _p), ("P", _p), ("Q", _p), ("mats", _p), ("beta", _p), ("scal", _p),
                ("attacker", _ll), ("terminal_penalty", _ll), ("n_steps", _ll), ("actor_linear", _ll),
                ("attacker_linear", _ll), ("track_bound", _ll), ("scratch", _p), ("xmax", _p)]


class ActStruct(ctypes.Structure):
    """``dslc_act_args`` of ``dslc_kernel.c``: the deployment act's arguments (its size is checked at load)."""

    _p, _ll = ctypes.c_void_p, ctypes.c_longlong
    _fields_ = [("xn", _p), ("phis", _p), ("Ws", _p), ("box", _p), ("Wc", _p), ("us", _p), ("M", _ll), ("n", _ll),
                ("feat_tanh", _ll)]


class Kernel:
    """ctypes bindings of the compiled step, pack and act functions for one error model."""

    def __init__(self, path: Path, variant: str = "", dims: tuple[int, int, int] | None = None):
        lib = native.load_library(path)   # checked against its build record first
        try:
            self._bind(lib, path, dims)
        except AttributeError as exc:   # a library without this kernel's symbols
            raise KernelUnavailable(f"{path}: not this kernel's library ({exc})") from None
        self.lib, self.path, self.variant = lib, str(path), variant

    def _bind(self, lib, path, dims):
        vp, ll, d = ctypes.c_void_p, ctypes.c_longlong, ctypes.c_double
        sizes = lib.dslc_sizes
        sizes.restype, sizes.argtypes = ll, [ll]
        structs = (sizes(3), sizes(4))
        expected = (ctypes.sizeof(WorkspaceStruct), ctypes.sizeof(ActStruct))
        if structs != expected or (dims is not None and tuple(sizes(i) for i in range(3)) != dims):
            raise KernelUnavailable(f"{path}: built for (NX, NU, K) = {tuple(sizes(i) for i in range(3))} and "
                                    f"(workspace, act) structs of {structs} bytes, expected {dims} and {expected}")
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
        self.act.argtypes = [vp]
        #: True: the library computes tanh itself (libmvec); else numpy's np.tanh is used.
        self.tanh_in_c = bool(lib.dslc_tanh_in_c())


class ActArgs:
    """The arguments of the deployment act for one team (:class:`ActStruct`), kept between calls:
    :meth:`__call__` writes only the addresses that change (features, output) and the weights'
    when :meth:`bind` is given new arrays."""

    def __init__(self, m: int, n: int, box_s: np.ndarray, feat_tanh: bool):
        self.box = np.ascontiguousarray(box_s, float)
        self.struct = ActStruct(box=self.box.ctypes.data, M=m, n=n, feat_tanh=int(feat_tanh))
        self.ptr_addr = ctypes.addressof(self.struct)
        self.bound: tuple = (None, None)                     # (W_s, W_c) whose addresses are written

    def bind(self, Ws: np.ndarray, Wc: np.ndarray) -> None:
        """Point the struct at C-contiguous float64 weights W_s [M, n, NU], W_c [M, F]."""
        self.struct.Ws, self.struct.Wc = Ws.ctypes.data, Wc.ctypes.data
        self.bound = (Ws, Wc)

    def __call__(self, kernel: Kernel, x_addr: int, phi_addr: int, us_addr: int) -> float:
        """J of ``kernel``'s act; writes u_s [M, NU] at ``us_addr`` from x_N [M, n] and the actor
        features [M, n]."""
        s = self.struct
        s.xn, s.phis, s.us = x_addr, phi_addr, us_addr
        return kernel.act(self.ptr_addr)


def _aligned(count: int) -> np.ndarray:
    """``count`` zero doubles at a 64-byte boundary (a block row of 8 lanes is one cache line)."""
    buf = np.zeros(count + 8)
    skip = (-buf.ctypes.data % 64) // 8
    return buf[skip:skip + count]


def blocked(a: np.ndarray, nblk: int) -> np.ndarray:
    """:func:`_blocked` (for the costate pass's per-step tables)."""
    return _blocked(a, nblk)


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
    rows of BLOCK robots.  ``consts`` = (P [M, NX, NX], Q [n, n], [R_s, R_a, R_s^-1, R_a^-1]
    (NU x NU row-major each), beta [M], [T, eta_c, eta_s, eta_a, box_s (NU), box_a (NU)],
    attacker).  :attr:`struct` is the C struct ``dslc_ws`` pointing at them.
    """

    def __init__(self, m: int, k: int, n_steps: int, consts, actor: str, attacker_kind: str, terminal_penalty: bool,
                 track_bound: bool = False, *, nx: int = 4, nu: int = 2):
        n = nx * (k + 1)
        f = n * (n + 1) // 2
        nblk = -(-m // BLOCK)
        z = lambda rows: _aligned(nblk * rows * BLOCK)  # noqa: E731
        P, Q, mats, beta, scal, attacker = consts
        self.m, self.n_steps, self.attacker, self.nx = m, n_steps, bool(attacker), nx
        self.shapes = ((m, f), (m, n, nu), (m, n, nu))         # W_c, W_s, W_a (the C code trusts them)
        self.x, self.xn, self.phic, self.th = [z(nx), z(nx)], [z(n), z(n)], z(f), z(nx)
        self.W = (z(f), z(nu * n), z(nu * n))
        self.P, self.Q, self.mats, self.scal = _blocked(P.reshape(m, nx * nx), nblk), Q, mats, scal
        self.beta = _blocked(beta.reshape(m, 1), nblk)
        lin_s, lin_a = actor == "linear", attacker_kind == "linear"
        self.tanh = not lin_s or (self.attacker and not lin_a)
        self.scratch = z(4 * nu + nx * nu + nx + 1 + 2 * n)     # S_ROWS of dslc_kernel.c
        #: max |x_i,c| over the predicted states of the last pass (with ``track_bound``).
        self.xmax = np.zeros(1)
        self.tables = np.zeros((3, n_steps + 1), np.uint64)   # per step: neighbours, mask, params addresses
        a = lambda arr: arr.ctypes.data  # noqa: E731
        self.struct = WorkspaceStruct(
            x=(ctypes.c_void_p * 2)(a(self.x[0]), a(self.x[1])), xn=(ctypes.c_void_p * 2)(a(self.xn[0]), a(self.xn[1])),
            phic=a(self.phic), th=a(self.th), nb=a(self.tables[0]), mask=a(self.tables[1]), par=a(self.tables[2]),
            Wc=a(self.W[0]), Ws=a(self.W[1]), Wa=a(self.W[2]), P=a(self.P), Q=a(self.Q), mats=a(self.mats),
            beta=a(self.beta), scal=a(self.scal), attacker=int(self.attacker), terminal_penalty=int(terminal_penalty),
            n_steps=n_steps, actor_linear=int(lin_s), attacker_linear=int(lin_a), track_bound=int(track_bound),
            scratch=a(self.scratch), xmax=a(self.xmax))
        self.ptr_addr = ctypes.addressof(self.struct)


def learning_pass(kernel: Kernel, ws: Workspace, x0: np.ndarray, steps, Wc, Ws, Wa) -> float:
    """One pass in place on the C-contiguous weights.

    ``steps`` are the addresses (neighbours int64 [M, K], mask float [M, K], params float [M, NP])
    of the N + 1 steps, ``x0`` C-contiguous [M, NX].  One C call when the library computes the
    tanh features itself (or none are needed); otherwise one call per step, with numpy's
    ``np.tanh`` of the blocked state in between.  Returns the sum over the N steps of
    mean_i zeta_i^2.
    """
    m = ws.m
    if x0.shape != (m, ws.nx) or Wc.shape != ws.shapes[0] or Ws.shape != ws.shapes[1] or Wa.shape != ws.shapes[2]:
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


class CostateStruct(ctypes.Structure):
    """``dslc_cws`` of ``dslc_kernel.c``, the costate pass's buffers (its size is checked at load)."""

    _p, _ll = ctypes.c_void_p, ctypes.c_longlong
    _fields_ = [("x", _p * 2), ("xn", _p * 2), ("fz", _p * 2), ("th", _p), ("nb", _p), ("mask", _p), ("par", _p),
                ("dest", _p), ("Wc", _p),
                ("Ws", _p), ("Wa", _p), ("bc", _p), ("bs", _p), ("ba", _p), ("P2", _p), ("Q", _p), ("mats", _p),
                ("beta", _p), ("scal", _p), ("qidx", _p), ("nq", _ll), ("attacker", _ll), ("terminal_penalty", _ll), ("n_steps", _ll),
                ("actor_linear", _ll), ("attacker_linear", _ll), ("critic_linear", _ll), ("bias", _ll),
                ("track_bound", _ll), ("scratch", _p), ("xmax", _p)]


def _costate_symbol(kernel: Kernel, cached: str, name: str, size_name: str, struct, restype, argtypes):
    """``name`` of ``kernel``'s (already checked) library, bound once per kernel, after its
    ``size_name`` has confirmed the size of ``struct``."""
    fn = getattr(kernel, cached, None)
    if fn is None:
        try:
            size, fn = getattr(kernel.lib, size_name), getattr(kernel.lib, name)
        except AttributeError as exc:
            raise KernelUnavailable(f"{kernel.path}: not this kernel's library ({exc})") from None
        size.restype, size.argtypes = ctypes.c_longlong, []
        if size() != ctypes.sizeof(struct):
            raise KernelUnavailable(f"{kernel.path}: {struct.__name__} of {size()} bytes, expected "
                                    f"{ctypes.sizeof(struct)}")
        fn.restype, fn.argtypes = restype, argtypes
        setattr(kernel, cached, fn)
    return fn


def costate_function(kernel: Kernel):
    """``dslc_cpass`` of ``kernel``'s library (the struct size is checked)."""
    return _costate_symbol(kernel, "_cpass", "dslc_cpass", "dslc_csizes", CostateStruct, ctypes.c_double,
                           [ctypes.c_longlong, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p])


class CostateActStruct(ctypes.Structure):
    """``dslc_cact_args`` of ``dslc_kernel.c``: the costate deployment act (its size is checked at load)."""

    _p, _ll = ctypes.c_void_p, ctypes.c_longlong
    _fields_ = [("xn", _p), ("Ws", _p), ("bs", _p), ("Wc", _p), ("bc", _p), ("box", _p), ("us", _p), ("M", _ll),
                ("n", _ll), ("actor_linear", _ll), ("critic_linear", _ll), ("scale", ctypes.c_double)]


def costate_act_function(kernel: Kernel):
    """``dslc_cact`` of ``kernel``'s library (the struct size is checked)."""
    return _costate_symbol(kernel, "_cact", "dslc_cact", "dslc_cact_size", CostateActStruct, ctypes.c_double,
                           [ctypes.c_void_p])


def costate_act(kernel: Kernel, x_n: np.ndarray, weights, box_s: np.ndarray, scale: float,
                linear: tuple[bool, bool]) -> tuple[np.ndarray, float]:
    """(u_s [M, NU], J) of the costate learner's deployment at x_N (C-contiguous float64 [M, n]);
    ``weights`` = (W_c, W_s, b_c, b_s) C-contiguous float64, ``linear`` = (actor, critic)."""
    Wc, Ws, bc, bs = weights
    m, n = x_n.shape
    us = np.empty((m, Ws.shape[2]))
    args = CostateActStruct(xn=address(x_n), Ws=address(Ws), bs=address(bs), Wc=address(Wc), bc=address(bc),
                            box=box_s.ctypes.data, us=address(us), M=m, n=n, actor_linear=int(linear[0]),
                            critic_linear=int(linear[1]), scale=float(scale))
    return us, costate_act_function(kernel)(ctypes.addressof(args))


class CostateWorkspace:
    """Blocked buffers of one team size for :func:`costate_pass` (allocated once per reset).

    ``consts`` = (P + P' [M, NX, NX], Q [n, n], [R_s, R_a] (NU x NU row-major each), beta [M],
    [T, eta_c, eta_s, eta_a, gamma, s, box_s (NU), box_a (NU)], attacker); ``linear`` = (actor,
    attacker, critic) features are linear (else tanh(z / s)).
    """

    def __init__(self, m: int, k: int, n_steps: int, consts, linear: tuple[bool, bool, bool], terminal_penalty: bool,
                 bias: bool, track_bound: bool = False, *, nx: int = 4, nu: int = 2):
        n = nx * (k + 1)
        nblk = -(-m // BLOCK)
        z = lambda rows: _aligned(nblk * rows * BLOCK)  # noqa: E731
        P2, Q, mats, beta, scal, attacker = consts
        self.m, self.n_steps, self.nx = m, n_steps, nx
        self.shapes = ((m, n, n), (m, n, nu), (m, n, nu), (m, n), (m, nu), (m, nu))   # the C code trusts them
        self.x, self.xn, self.fz, self.th = [z(nx), z(nx)], [z(n), z(n)], [z(n), z(n)], z(nx)
        self.W = (z(n * n), z(n * nu), z(n * nu), z(n), z(nu), z(nu))
        self.P2, self.Q = _blocked(P2.reshape(m, nx * nx), nblk), np.ascontiguousarray(Q, float)
        rows, cols = np.nonzero(self.Q)                                   # row-major order: each row's sum in order
        self.qidx = np.ascontiguousarray(np.stack([rows, cols, rows * n + cols], axis=1), np.int64)
        self.mats, self.scal = np.ascontiguousarray(mats, float), np.ascontiguousarray(scal, float)
        self.beta = _blocked(beta.reshape(m, 1), nblk)
        self.scratch = z(2 * nu + nx * n + nx * nu + n + nx + n)   # C_ROWS of dslc_kernel.c
        self.xmax = np.zeros(1)
        self.tables = np.zeros((4, n_steps + 1), np.uint64)   # per step: neighbours, mask, params, slot table
        self.weights_ptr = (ctypes.c_void_p * 6)()
        a = lambda arr: arr.ctypes.data  # noqa: E731
        lin_s, lin_a, lin_c = linear
        self.struct = CostateStruct(
            x=(ctypes.c_void_p * 2)(a(self.x[0]), a(self.x[1])), xn=(ctypes.c_void_p * 2)(a(self.xn[0]), a(self.xn[1])),
            fz=(ctypes.c_void_p * 2)(a(self.fz[0]), a(self.fz[1])), th=a(self.th),
            nb=a(self.tables[0]), mask=a(self.tables[1]), par=a(self.tables[2]), dest=a(self.tables[3]),
            Wc=a(self.W[0]), Ws=a(self.W[1]), Wa=a(self.W[2]), bc=a(self.W[3]), bs=a(self.W[4]), ba=a(self.W[5]),
            P2=a(self.P2), Q=a(self.Q), mats=a(self.mats), beta=a(self.beta), scal=a(self.scal),
            qidx=a(self.qidx) if len(self.qidx) else None, nq=len(self.qidx),
            attacker=int(bool(attacker)), terminal_penalty=int(terminal_penalty), n_steps=n_steps,
            actor_linear=int(lin_s), attacker_linear=int(lin_a), critic_linear=int(lin_c), bias=int(bias),
            track_bound=int(track_bound), scratch=a(self.scratch), xmax=a(self.xmax))
        self.ptr_addr = ctypes.addressof(self.struct)


def costate_pass(kernel: Kernel, ws: CostateWorkspace, x0: np.ndarray, steps, weights) -> float:
    """One costate pass in place on the C-contiguous float64 ``weights`` (W_c, W_s, W_a, b_c, b_s,
    b_a).  ``steps`` are the addresses (neighbours, mask, params, blocked one-hot slot weights)
    of the N + 1 steps.  Returns the sum over the N steps of mean_i |e_i|^2."""
    if x0.shape != (ws.m, ws.nx) or tuple(w.shape for w in weights) != ws.shapes:
        raise ValueError(f"costate pass of {ws.m} robots got x0 {x0.shape} and weights "
                         f"{[w.shape for w in weights]}, expected {ws.shapes}")
    ws.tables.T[...] = steps
    for j, w in enumerate(weights):
        ws.weights_ptr[j] = address(w)
    return costate_function(kernel)(ws.m, ws.ptr_addr, address(x0), ctypes.addressof(ws.weights_ptr))


def kernel_source() -> str:
    """The hand-written loops (``solvers/dslc_kernel.c``, package data)."""
    from importlib.resources import files

    return files("solvers").joinpath("dslc_kernel.c").read_text()


def _variants(model):
    """(name, source, libs) of the builds to try, fastest first."""
    head = (f"#define DSLC_K {int(model.slots)}\n#define DSLC_B {BLOCK}\n#define NX {model.nx}\n#define NU {model.nu}\n"
            f"#define NPAR {model.n_params}\n")
    loops = kernel_source()
    try:
        vmodel = _block_model_source(model)
    except NotImplementedError:
        vmodel = None
    if vmodel is not None:
        body = "#define DSLC_VMODEL\n" + loops.replace("DSLC_MODEL_SOURCE", vmodel)
        mvec = ("-lmvec", "-lm")
        yield "block model, libmvec", head + "#define DSLC_MVEC\n" + body, mvec
        # A library cached by a machine with a newer glibc (vector tanh) may not load on this one.
        yield "block model, libmvec sin/cos", head + "#define DSLC_MVEC\n#define DSLC_NO_MVEC_TANH\n" + body, mvec
        yield "block model", head + body, ("-lm",)
    body = loops.replace("DSLC_MODEL_SOURCE", _model_source(model) + "\n")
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
            hit = Kernel(compile_library(source, libs=libs), name, (model.nx, model.nu, int(model.slots)))
        except KernelUnavailable as exc:
            why.append(_MEMO.setdefault(key, f"{name}: {exc}"))
            continue
        except OSError as exc:
            why.append(_MEMO.setdefault(key, f"{name}: compiled kernel failed to load: {exc}"))
            continue
        _MEMO[key] = hit
        return hit
    raise KernelUnavailable(why[0])
