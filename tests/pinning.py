"""What a value computed on one CPU promises on another: the tolerances of the pinned tests.

The certificates come out of an interior-point SDP (Clarabel, through cvxpy) whose iterates
depend on the BLAS kernels and on Clarabel's own CPU dispatch; everything the back-ends compute
starts from them (the learners' critic and actor, DRMPC's terminal cost).  A value recorded on
one CPU is therefore reproduced on another only to the accuracy the solver promises, carried
through the computation's sensitivity.  These helpers state both, and are the only source of
the pinned tests' tolerances (``pytest -m pinned``).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

#: Safety factor on a measured sensitivity: the cross-CPU error of a certificate points in no
#: particular direction, and the linear response to a random direction of norm d underestimates
#: the worst direction by at most about sqrt(n) for n perturbed entries (n = 16 M + 2 * 2 n_N M,
#: at most about 100 for the small teams pinned, so 10), and the response stays linear for
#: perturbations this small.
SENSITIVITY_FACTOR = 10.0
#: Random directions per sensitivity measurement.
SENSITIVITY_DRAWS = 2


def solver_accuracy(options: dict, status: str) -> float:
    """eps: the relative gap / feasibility Clarabel guarantees at ``status`` under ``options``
    (the settings the certificate code passed): ``tol_*`` at ``optimal``, Clarabel's
    ``reduced_tol_*`` at ``optimal_inaccurate``."""
    import clarabel

    if status == "optimal":
        return max(options["tol_gap_rel"], options["tol_feas"])
    assert status == "optimal_inaccurate", status
    d = clarabel.DefaultSettings()
    return max(options.get("reduced_tol_gap_rel", d.reduced_tol_gap_rel),
               options.get("reduced_tol_feas", d.reduced_tol_feas))


def cond(X) -> float:
    """Condition number of X (of the block-diagonal matrix when X is a stack of blocks)."""
    X = np.asarray(X)
    ev = np.linalg.eigvalsh(X if X.ndim == 3 else X[None])                               # [blocks, n]
    return float(ev.max() / ev.min())


def capture_solves(mp) -> list:
    """Record (options, status) of every Clarabel solve the certificate code makes (``mp``: a
    pytest MonkeyPatch)."""
    from workbench.certificates import continuous, sdp

    seen = []
    real = sdp.solve_clarabel

    def spy(prob, options, overrides=None):
        status = real(prob, options, overrides)
        seen.append(({**options, **(overrides or {})}, status))
        return status

    mp.setattr(sdp, "solve_clarabel", spy)
    mp.setattr(continuous, "solve_clarabel", spy)
    return seen


def p_accuracy(synthesis, solve) -> float:
    """Relative accuracy of P = X^-1 from one SDP solve: 2 cond(X) sqrt(eps).

    An SDP's error bound (Sturm, "Error bounds for linear matrix inequalities", SIAM J. Optim.
    2000) has exponent 1/2 when the optimum is not strictly complementary (degree of
    singularity 1): an iterate within eps of optimality and feasibility is within O(sqrt(eps))
    ||X|| of the optimal set.  The relative error of an inverse is at most cond(X) times that
    of X (to first order).  Two solves (here and the recorded one) give the factor 2.
    """
    return 2 * cond(synthesis.X) * np.sqrt(solver_accuracy(*solve))


def certificate_accuracy(problem) -> float:
    """:func:`p_accuracy` of the certificate the back-ends of ``problem`` start from: the
    problem's own and its defence-only (beta = 0) one, which ``terminal_penalty`` falls back to
    when the attacked one is infeasible (the larger of the two)."""
    from workbench import terminal_penalty as tp

    bounds = []
    for prob in (problem, tp._with_beta(problem, 0.0)):
        with pytest.MonkeyPatch.context() as mp:
            seen = capture_solves(mp)
            s = tp.synthesise_problem(prob)
        if seen and seen[-1][1] in ("optimal", "optimal_inaccurate") and s.X is not None:
            bounds.append(p_accuracy(s, seen[-1]))
    return max(bounds)


def perturbed_penalty(delta: float, rng):
    """``terminal_penalty`` with P, K_s, K_a moved by a random relative perturbation of size
    ``delta`` (P kept symmetric)."""
    from workbench import terminal_penalty as tp

    real = tp.terminal_penalty

    def move(a, sym=False):
        if a is None:
            return None
        r = rng.uniform(-1.0, 1.0, np.shape(a))
        if sym:
            r = (r + np.swapaxes(r, -1, -2)) / 2
        return np.asarray(a) * (1.0 + delta * r)

    def penalty(problem):
        t = real(problem)
        return dataclasses.replace(t, P=move(t.P, sym=True), K_s=move(t.K_s), K_a=move(t.K_a))

    return penalty


def with_perturbed_certificate(delta: float, rng, run):
    """``run()`` with every back-end's terminal penalty moved by ``delta`` (:func:`perturbed_penalty`)."""
    from solvers.drmpc import controller as drmpc_controller
    from workbench import terminal_penalty as tp

    penalty = perturbed_penalty(delta, rng)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(tp, "terminal_penalty", penalty)
        mp.setattr(drmpc_controller, "terminal_penalty", penalty)
        return run()
