r"""The authors' DRHRL learner (``dlpc_online_train_scales_to_10000.py``), ported index for index
and batched over robots.

Robots are 0-based here (the script's robot ``i`` is row ``i - 1``); ``M`` is the team size.
Everything below is the script's own setting, quirks included; docs/reproduce.md lists them.

Plant (semi-implicit Euler, tau = 0.05 s, no input bounds), pose ``q = [p_x, p_y, theta, v]``,
input ``u = [a, omega]`` (absolute)::

    v+ = v + tau a,  p_x+ = p_x + tau v+ cos(theta),  p_y+ = p_y + tau v+ sin(theta),
    theta+ = wrap(theta + tau omega)          (one conditional +-2 pi)

The reference is the same rule at a = 0, omega = 0, v = 1.

Errors (body frame, ``T(theta)`` rotates the position block)::

    e_i = T_i (A_i (s_p - q_i) + o1_i) + T_i (B_i (s_q - q_i) + o2_i) + C_i (q_r - q_i)

with, per robot, the partners ``p_i, q_i`` (row ``M`` of the extended pose array is the
reference), the masks ``A, B, C`` and the offsets ``o1, o2`` of :func:`error_layout`.

Actor ``u_i = W_i tanh(z_i / 2) + b_i`` and critic ``lambda_i = W^c_i tanh(z_i / 2) + b^c_i`` on
the neighbourhood error ``z_i = [e_i; e_{n1(i)}; e_{n2(i)}]`` (a 12-vector), trained by one step
of ``W <- W - lr delta tanh(z / 2)^T``, ``b <- b - lr delta`` with::

    delta_actor  = 2 R u_i + gamma G_i^T (lambda+_i[own] + lambda+_{a_i}[slot] + lambda+_{b_i}[slot])
    delta_critic = lambda_i - (2 Q z_i + gamma J_i^T [lambda+_i[own]; lambda+_{a_i}[slot]; lambda+_{b_i}[slot]])

``G_i`` is the script's input Jacobian and ``J_i`` its block matrix of state Jacobians
(``sys_process_four``, an approximation that is reproduced, not corrected); ``lambda+`` is the
critic at the predicted error, or the terminal costate ``[2 P_i e_i; 0; 0]`` at the horizon's
last step.

Random numbers: the one documented exception to the project's ``numpy.random.Generator`` rule.
The script draws from numpy's legacy global MT19937 stream (``np.random.rand`` after
``np.random.seed``); its network redraws continue that stream, so the port uses
``np.random.RandomState(seed)`` advanced past the draws the script made before the first step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Sampling time of the script [s].
TAU = 0.05
#: Discount.
GAMMA = 0.95
#: Learning rates of actor and critic.
LR_ACTOR, LR_CRITIC = 0.2, 0.4
#: Stage weights: Q = 0.01 I_12, R = 0.005 I_2 (the script's ``scale`` times I and 0.5 I).
Q_DIAG, R_DIAG = 0.01, 0.005
#: Prediction horizon (passes of the learning loop per control step).
HORIZON = 10
#: Network inputs are the errors divided by this (the script's ``state_bound1``).
INPUT_SCALE = 2.0
#: Robot 1's error bound of the retry rule: during step 0, and after the first plant step has
#: set the script's global ``state_bound`` to 2.
BOUND_FIRST, BOUND_LATER = 5.0, 2.0
#: Failed passes after which every network is redrawn (the script's ``MaxTrials``).
MAX_TRIALS = 30
#: The reference's speed and yaw rate.
V_REF, W_REF = 1.0, 0.0
#: Draws per robot of one network creation: actor W (2x12), b (2x1), critic W (12x12), b (12x1).
DRAWS_PER_ROBOT = 24 + 2 + 144 + 12
#: Smallest team the script's index layout holds together (README of the records).
MIN_ROBOTS = 5


# ----------------------------------------------------------------------------- index layout
@dataclass(frozen=True)
class Layout:
    """The script's index sets for a team of ``M`` robots, as arrays (0-based).

    Attributes
    ----------
    nb : [M, 3]          neighbourhood of the actor/critic inputs (own, slot 1, slot 2)
    jac : [M, 2]         the ``PresentState2``, ``PresentState4`` partners of ``sys_process_four``
    lam_rob, lam_slot : [M, 2]  whose predicted costate, and which 4-slot of it, enters robot i's
                         targets (a, b)
    jac_kind : [M, 2]    which partner Jacobian of robots a_i, b_i (0: ``MSJ12``, 1: ``MSJ14``)
                         fills the first block row of the critic target
    """

    M: int
    nb: np.ndarray
    jac: np.ndarray
    lam_rob: np.ndarray
    lam_slot: np.ndarray
    jac_kind: np.ndarray


def layout(M: int) -> Layout:
    """Index sets of the script for ``M`` robots (see :class:`Layout`)."""
    i = np.arange(M)
    nb = np.stack([i, i - 1, i + 1], axis=1)  # inner robots: (i, i-1, i+1)
    nb[0] = (0, 1, M - 1)
    nb[M - 1] = (M - 1, 0, M - 2)
    jac = np.stack([i - 1, i + 1], axis=1)
    jac[0] = (M - 1, 1)  # sys_process_four(..., PresentState[num], PresentState[2])
    jac[M - 1] = (M - 2, 0)
    # inner robots take FutureLambda[i-1][8:12] and FutureLambda[i+1][4:8]; at robots 2 and
    # num-1 (rows 1, M-2) those are not the slots where robot i sits in its neighbour's input
    lam_rob = np.stack([i - 1, i + 1], axis=1)
    lam_slot = np.tile([2, 1], (M, 1))
    lam_rob[0], lam_slot[0] = (1, M - 1), (1, 1)
    lam_rob[M - 1], lam_slot[M - 1] = (0, M - 2), (2, 2)
    jac_kind = np.tile([1, 0], (M, 1))  # MJ[i-1, 4], MJ[i+1, 3]
    jac_kind[0] = (0, 0)  # MJ[2, 3], MJ[num, 3]
    jac_kind[M - 1] = (1, 1)  # MJ[1, 4], MJ[num-1, 4]
    return Layout(M, nb, jac, lam_rob, lam_slot, jac_kind)


@dataclass(frozen=True)
class ErrorLayout:
    """Partners, masks and offsets of the error definition (module docstring).

    Attributes
    ----------
    p, q : [M]             partner rows in the extended pose array (row M is the reference)
    A, B, C : [M, 4]       component masks
    o1, o2 : [M, 4]        offsets inside the first and the second rotation
    """

    p: np.ndarray
    q: np.ndarray
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    o1: np.ndarray
    o2: np.ndarray


def error_layout(desired_f: np.ndarray, variant: str) -> ErrorLayout:
    """The error definition of one of the script's three places that compute it.

    ``variant``: ``"initial"`` (before the first step), ``"learn"`` (the learning pass's
    prediction) or ``"plant"`` (``draw_fig2Scale``).  They differ for robot 1 (the learning
    pass adds robot 1's offset outside the rotation) and for robot num (the plant takes
    column 2(num-2)-2 of ``DesiredF`` for its first offset, the others 2(num-1)-2).
    ``desired_f`` : [4, 2(M-1)].
    """
    M = desired_f.shape[1] // 2 + 1
    DF = np.asarray(desired_f, dtype=float)
    full, pos, ang = np.ones(4), np.array([1.0, 1, 0, 0]), np.array([0.0, 0, 1, 1])
    i = np.arange(M)
    p, q = i - 1, i + 1
    A = np.tile(pos, (M, 1))
    B = A.copy()
    C = np.tile(ang, (M, 1))
    o1 = np.zeros((M, 4))
    o2 = np.zeros((M, 4))
    inner = i[1:M - 1]
    o1[inner] = DF[:, 2 * inner - 2].T  # script robot s = i + 1: DesiredF[:, 2(s-1)-2]
    o2[inner] = DF[:, 2 * inner - 1].T
    # robot 1: its full state against the reference plus its full difference to robot num
    p[0], q[0] = M, M - 1
    A[0], B[0], C[0] = full, full, 0.0
    o2[0] = -DF[:, 2 * (M - 1) - 1]
    # robot num: full differences to robots num-1 and 1
    p[M - 1], q[M - 1] = M - 2, 0
    A[M - 1], B[M - 1] = full, full
    col = 2 * (M - 2) - 2 if variant == "plant" else 2 * (M - 1) - 2
    o1[M - 1] = DF[:, col]
    o2[M - 1] = DF[:, 2 * (M - 1) - 1]
    return ErrorLayout(p, q, A, B, C, o1, o2)


# ----------------------------------------------------------------------------- model pieces
def wrap(theta: np.ndarray) -> np.ndarray:
    """The script's wrap: one conditional subtraction or addition of 2 pi."""
    return np.where(theta > np.pi, theta - 2 * np.pi, np.where(theta < -np.pi, theta + 2 * np.pi, theta))


def plant(q: np.ndarray, u: np.ndarray) -> np.ndarray:
    """One semi-implicit Euler step (the script's ``robot``); q [M, 4], u [M, 2] = [a, omega]."""
    v = q[:, 3] + TAU * u[:, 0]  # [M]
    out = np.empty_like(q)
    out[:, 0] = q[:, 0] + TAU * v * np.cos(q[:, 2])
    out[:, 1] = q[:, 1] + TAU * v * np.sin(q[:, 2])
    out[:, 2] = wrap(q[:, 2] + TAU * u[:, 1])
    out[:, 3] = v
    return out


def reference_step(r: np.ndarray) -> np.ndarray:
    """The virtual leader's step (the script's ``desired_position``); r [4]."""
    return np.array([r[0] + TAU * V_REF * np.cos(r[2]), r[1] + TAU * V_REF * np.sin(r[2]),
                     float(wrap(np.array(r[2] + TAU * W_REF))), V_REF])


def rotate(theta: np.ndarray, w: np.ndarray) -> np.ndarray:
    """T(theta) w, row by row: [c w1 + s w2, -s w1 + c w2, w3, w4]; theta [M], w [M, 4]."""
    c, s = np.cos(theta), np.sin(theta)
    out = w.copy()
    out[:, 0] = c * w[:, 0] + s * w[:, 1]
    out[:, 1] = -s * w[:, 0] + c * w[:, 1]
    return out


def errors(q: np.ndarray, r: np.ndarray, lay: ErrorLayout) -> np.ndarray:
    """The script's errors of the poses q [M, 4] against the reference r [4] -> [M, 4]."""
    ext = np.vstack([q, r])  # [M + 1, 4]
    th = q[:, 2]
    return (rotate(th, lay.A * (ext[lay.p] - q) + lay.o1) + rotate(th, lay.B * (ext[lay.q] - q) + lay.o2)
            + lay.C * (r - q))


def jacobians(e: np.ndarray, u: np.ndarray, q: np.ndarray, lay: Layout):
    """The script's hand-written Jacobian model ``sys_process_four``, batched.

    Returns ``(MSJ1 [M,4,4], MCJ1 [M,4,2], MSJ12 [M,4,4], MSJ14 [M,4,4])`` for robot i called
    with its own error and input, its pose and the poses of ``lay.jac[i]``."""
    M = e.shape[0]
    th1 = q[:, 2]
    q2, q4 = q[lay.jac[:, 0]], q[lay.jac[:, 1]]  # [M, 4]
    d2, d4 = q2[:, 2] - th1, q4[:, 2] - th1
    v2, v4 = q2[:, 3], q4[:, 3]
    u2 = u[:, 1]
    s1 = np.zeros((M, 4, 4))
    s1[:, 0, 0] = 1.0
    s1[:, 0, 1] = TAU * u2
    s1[:, 0, 2] = -TAU * np.sin(e[:, 2]) * V_REF - TAU * np.sin(d2) * v2 - TAU * np.sin(d4) * v4
    s1[:, 0, 3] = 2 * TAU
    s1[:, 1, 0] = -TAU * u2
    s1[:, 1, 1] = 1.0
    s1[:, 1, 2] = TAU * np.cos(e[:, 2]) * V_REF + TAU * np.cos(d2) * v2 + TAU * np.cos(d4) * v4
    s1[:, 2, 2] = 1.0
    s1[:, 3, 3] = 1.0
    c1 = np.zeros((M, 4, 2))
    c1[:, 0, 1] = e[:, 1] * TAU
    c1[:, 1, 1] = -e[:, 0] * TAU
    c1[:, 2, 1] = -TAU
    c1[:, 3, 0] = -TAU
    s12 = np.zeros((M, 4, 4))
    s14 = np.zeros((M, 4, 4))
    for out, d, v in ((s12, d2, v2), (s14, d4, v4)):
        out[:, 0, 2] = TAU * np.sin(d) * v
        out[:, 0, 3] = -TAU * np.cos(d)
        out[:, 1, 2] = -TAU * np.cos(d) * v
        out[:, 1, 3] = -TAU * np.sin(d)
    return s1, c1, s12, s14


def neighbourhood(e: np.ndarray, lay: Layout) -> np.ndarray:
    """z_i = [e_i; e_{n1}; e_{n2}]: [M, 4] -> [M, 12]."""
    return e[lay.nb].reshape(e.shape[0], 12)


def bound_ok(e1: np.ndarray, bound: float) -> bool:
    """The script's test ``max(abs(PresentError[1]) - state_bound) <= 0``, with Python's builtin
    ``max`` over the rows (a NaN first row is kept, a later NaN never wins), as written."""
    d = np.abs(e1) - bound
    m = d[0]
    for x in d[1:]:
        if x > m:
            m = x
    return bool(m <= 0)


# ----------------------------------------------------------------------------- weights
@dataclass
class Weights:
    """Actor and critic weights of the team: Wa [M,2,12], ba [M,2], Wc [M,12,12], bc [M,12]."""

    Wa: np.ndarray
    ba: np.ndarray
    Wc: np.ndarray
    bc: np.ndarray

    def copy(self) -> "Weights":
        return Weights(self.Wa.copy(), self.ba.copy(), self.Wc.copy(), self.bc.copy())

    def norms(self) -> np.ndarray:
        """The records' ``wnorm`` row: each actor's ||[W, b]||_F, then each critic's -> [2M]."""
        a = np.sqrt((self.Wa ** 2).sum(axis=(1, 2)) + (self.ba ** 2).sum(axis=1))
        c = np.sqrt((self.Wc ** 2).sum(axis=(1, 2)) + (self.bc ** 2).sum(axis=1))
        return np.concatenate([a, c])


def draw_weights(stream: np.random.RandomState, M: int) -> Weights:
    """One creation of every network, robot by robot in the script's order (actor W, actor b,
    critic W, critic b), each ``rand - 0.5`` from the legacy stream."""
    x = stream.rand(M, DRAWS_PER_ROBOT) - 0.5  # [M, 182], C order = the script's draw order
    return Weights(x[:, :24].reshape(M, 2, 12).copy(), x[:, 24:26].copy(),
                   x[:, 26:170].reshape(M, 12, 12).copy(), x[:, 170:182].copy())


def initial_poses(stream: np.random.RandomState, M: int) -> np.ndarray:
    """The script's initial poses from the legacy stream (after the weights) -> [M, 4]."""
    i = np.arange(1, M + 1)
    rnd = stream.rand(M)
    lower = i <= 0.5 * M
    px = np.where(lower, -2.0 * (i - 1) + rnd, 2.0 * (i - M) + rnd)
    return np.stack([px, np.where(lower, -1.0, 1.0), np.zeros(M), np.ones(M)], axis=1)


def seeded_stream(seed: int, M: int):
    """The legacy stream (the documented exception to the Generator rule) positioned where the
    script's first redraw would draw, with the initial weights and poses it drew on the way.

    Returns ``(stream, weights0, poses0)``."""
    stream = np.random.RandomState(seed)  # legacy MT19937: the script's np.random.seed(seed)
    w0 = draw_weights(stream, M)
    q0 = initial_poses(stream, M)
    return stream, w0, q0


# ----------------------------------------------------------------------------- the pass
@dataclass
class Setting:
    """What a reproduction runs from (a record's inputs)."""

    q0: np.ndarray            # [M, 4]
    r0: np.ndarray            # [4]
    desired_f: np.ndarray     # [4, 2(M-1)]
    P: np.ndarray             # [M, 4, 4]
    weights0: Weights
    seed: int
    steps: int
    max_passes: np.ndarray = None  # [steps] cap of passes per step (None: DEFAULT_MAX_PASSES)


def script_formation(M: int) -> np.ndarray:
    """The script's ``DesiredF`` for ``M`` robots -> [4, 2(M-1)]: column 0 is (-2, 0), each
    next column the negated previous one, except x and y swapped at columns M-3 and 2(M-1)-1
    and swapped and negated at column M-1."""
    n = 2 * (M - 1)
    DF = np.zeros((4, n))
    DF[0, 0] = -2.0
    for i in range(1, n):  # setup, once: the script's own recursion over columns
        if i < M - 3 or (i > M - 3 and i != M - 1 and i < n - 1):
            DF[:, i] = -DF[:, i - 1]
        elif i == M - 3 or i == n - 1:
            DF[:2, i] = DF[1, i - 1], DF[0, i - 1]
        elif i == M - 1:
            DF[:2, i] = -DF[1, i - 1], -DF[0, i - 1]
    return DF


def scaled_setting(P6: np.ndarray, M: int, seed: int, steps: int) -> Setting:
    """The script's own initial setting for ``M`` robots from ``seed`` (its weights and poses
    from the legacy stream, its formation, the reference at (0, -1, 0, 1)), with the terminal
    matrices ``P6`` [k, 4, 4] of a record (k <= 6; robots beyond the k-th take the last, as the
    script gives P6 to robots beyond the sixth)."""
    _, w0, q0 = seeded_stream(seed, M)
    P = np.concatenate([P6[:M], np.repeat(P6[-1:], max(M - len(P6), 0), axis=0)])
    return Setting(q0, np.array([0.0, -1.0, 0.0, 1.0]), script_formation(M), P, w0, seed, steps)


@dataclass
class Result:
    """A reproduced run: poses, errors and inputs at the start of each step, the final ones."""

    q: np.ndarray             # [steps + 1, M, 4]
    e: np.ndarray             # [steps + 1, M, 4]
    u: np.ndarray             # [steps, M, 2] = [a, omega]
    passes: np.ndarray        # [steps]
    reinit: np.ndarray        # [steps]
    wnorm: np.ndarray         # [steps, 2M]
    weights: Weights
    steps_done: int
    stuck_at: int = -1        # step whose passes reached the cap, or -1
    step_time: np.ndarray = None  # [steps] wall time per control step [s]
    predictions: np.ndarray = None  # [steps] prediction steps run (all passes)
    r: np.ndarray = None      # [steps + 1, 4] the reference at each step start


class NumpyPass:
    """The reference path: one prediction step of the learning pass and the plant step, numpy."""

    def __init__(self, desired_f: np.ndarray, P: np.ndarray):
        M = desired_f.shape[1] // 2 + 1
        self.lay = layout(M)
        self.err_learn = error_layout(desired_f, "learn")
        self.err_plant = error_layout(desired_f, "plant")
        self.P = np.asarray(P, dtype=float)
        self.M = M

    def predict(self, q, e, r, w: Weights, terminal: bool):
        """One step of the horizon: weights updated in place; returns (q+, e+, r+)."""
        lay, M = self.lay, self.M
        z = neighbourhood(e, lay)                                     # [M, 12]
        tc = np.tanh(z / INPUT_SCALE)                                 # [M, 12]
        u = np.einsum("mij,mj->mi", w.Wa, tc) + w.ba                  # [M, 2]
        q1 = plant(q, u)                                              # [M, 4]
        r1 = reference_step(r)
        s1, c1, s12, s14 = jacobians(e, u, q, lay)
        e1 = errors(q1, r1, self.err_learn)                          # [M, 4]
        tf = np.tanh(neighbourhood(e1, lay) / INPUT_SCALE)            # [M, 12]
        if terminal:
            lam1 = np.zeros((M, 12))
            lam1[:, :4] = 2 * np.einsum("mij,mj->mi", self.P, e1)
        else:
            lam1 = np.einsum("mij,mj->mi", w.Wc, tf) + w.bc           # [M, 12]
        lam0 = np.einsum("mij,mj->mi", w.Wc, tc) + w.bc               # [M, 12]
        lam3 = lam1.reshape(M, 3, 4)
        own = lam3[:, 0]                                              # [M, 4]
        la = lam3[lay.lam_rob[:, 0], lay.lam_slot[:, 0]]              # [M, 4]
        lb = lam3[lay.lam_rob[:, 1], lay.lam_slot[:, 1]]              # [M, 4]
        c1T = c1.transpose(0, 2, 1)                                   # [M, 2, 4]
        d_a = 2 * R_DIAG * u + GAMMA * (np.einsum("mij,mj->mi", c1T, own) + np.einsum("mij,mj->mi", c1T, la)
                                        + np.einsum("mij,mj->mi", c1T, lb))  # [M, 2]
        w.Wa -= LR_ACTOR * d_a[:, :, None] * tc[:, None, :]
        w.ba -= LR_ACTOR * d_a
        part = np.stack([s12, s14], axis=1)                           # [M, 2, 4, 4]
        ja = part[lay.lam_rob[:, 0], lay.jac_kind[:, 0]]              # [M, 4, 4]
        jb = part[lay.lam_rob[:, 1], lay.jac_kind[:, 1]]
        Z = np.zeros((M, 4, 4))
        T = lambda x: x.transpose(0, 2, 1)  # noqa: E731
        J = np.block([[T(s1), T(ja), T(jb)],
                      [T(s12), T(s1[lay.lam_rob[:, 0]]), Z],
                      [T(s14), Z, T(s1[lay.lam_rob[:, 1]])]])         # [M, 12, 12]
        target = 2 * Q_DIAG * z + GAMMA * np.einsum("mij,mj->mi", J, np.concatenate([own, la, lb], axis=1))
        d_c = lam0 - target                                           # [M, 12]
        w.Wc -= LR_CRITIC * d_c[:, :, None] * tc[:, None, :]
        w.bc -= LR_CRITIC * d_c
        return q1, e1, r1

    def act(self, e, w: Weights) -> np.ndarray:
        """The actor's input [a, omega] at the errors e [M, 4] -> [M, 2]."""
        tc = np.tanh(neighbourhood(e, self.lay) / INPUT_SCALE)
        return np.einsum("mij,mj->mi", w.Wa, tc) + w.ba

    def plant_step(self, q, e, r, w: Weights):
        """``draw_fig2Scale``: the actor acts, the plant and the reference advance; returns
        (u, q+, e+, r+)."""
        u = self.act(e, w)
        q1 = plant(q, u)
        r1 = reference_step(r)
        return u, q1, errors(q1, r1, self.err_plant), r1


#: Default cap of passes at one step when the record gives none (about 33 redraws).
DEFAULT_MAX_PASSES = 1000


def reproduce(setting: Setting, stepper=None, *, clock=None) -> Result:
    """Run the script's main loop from ``setting`` for ``setting.steps`` control steps.

    Per step: passes of :data:`HORIZON` predictions from the step's start, each with the
    weights the previous pass reached, until one completes with robot 1's error inside the
    bound at every prediction (``bound_ok`` before each); every :data:`MAX_TRIALS` failures
    every network is redrawn from the legacy stream; then the plant step.  ``stepper``
    provides ``predict`` and ``plant_step`` (default :class:`NumpyPass`); a step whose passes
    reach its cap stops the run (``stuck_at``).
    """
    import time

    clock = clock or time.perf_counter
    M, n = setting.q0.shape[0], setting.steps
    stepper = stepper or NumpyPass(setting.desired_f, setting.P)
    stream, _, _ = seeded_stream(int(setting.seed), M)
    w = setting.weights0.copy()
    q = np.array(setting.q0, dtype=float)
    r = np.array(setting.r0, dtype=float)
    e = errors(q, r, error_layout(setting.desired_f, "initial"))
    Q = np.full((n + 1, M, 4), np.nan)
    E = np.full((n + 1, M, 4), np.nan)
    U = np.full((n, M, 2), np.nan)
    Rr = np.full((n + 1, 4), np.nan)
    passes = np.zeros(n, dtype=np.int64)
    reinit = np.zeros(n, dtype=np.int64)
    preds = np.zeros(n, dtype=np.int64)
    wnorm = np.full((n, 2 * M), np.nan)
    times = np.full(n, np.nan)
    stuck = -1
    # the script's failed passes overflow and go NaN before a redraw: its behaviour, kept quiet
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        for k in range(n):
            t0 = clock()
            bound = BOUND_FIRST if k == 0 else BOUND_LATER
            cap = DEFAULT_MAX_PASSES if setting.max_passes is None else int(setting.max_passes[k])
            f = 1
            while True:
                passes[k] += 1
                qk, ek, rk = q, e, r
                steps = 0
                while steps < HORIZON and bound_ok(ek[0], bound):
                    qk, ek, rk = stepper.predict(qk, ek, rk, w, steps == HORIZON - 1)
                    steps += 1
                preds[k] += steps
                if steps == HORIZON:
                    break
                f += 1
                if f > MAX_TRIALS:
                    w = draw_weights(stream, M)
                    reinit[k] += 1
                    f = 1
                if passes[k] >= cap:
                    stuck = k
                    break
            if stuck >= 0:
                break
            u, q1, e1, r1 = stepper.plant_step(q, e, r, w)
            Q[k], E[k], U[k], Rr[k] = q, e, u, r
            q, e, r = q1, e1, r1
            wnorm[k] = w.norms()
            times[k] = clock() - t0
    done = stuck if stuck >= 0 else n
    Q[done], E[done], Rr[done] = q, e, r
    return Result(Q[:done + 1], E[:done + 1], U[:done], passes[:done], reinit[:done], wnorm[:done], w, done,
                  stuck, times[:done], preds[:done], Rr[:done + 1])
