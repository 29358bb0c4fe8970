"""Symbolic pieces of the DSLC learner shared by its reference path (:mod:`solvers.dslc`) and its
compiled kernel (:mod:`solvers.dslc_kernel`): both build from these CasADi Functions, so that the
two paths differentiate the same expressions."""

from __future__ import annotations

import casadi as ca


def costate_step_function(model, prediction: str = "model"):
    """CasADi Function ``(x_N [n], u [NU], p [2K+3], T [1]) -> (x_i^+ [NX], A [NX, n], B [NX, NU])``:
    one Euler step of the prediction model, x_i^+ = x_i + T xdot_i, and its exact Jacobians
    A = dx_i^+/dx_N, B = dx_i^+/du by CasADi (``prediction="linear"``: xdot = A_N x_N + B u of
    the model's linearisation).  Shared by the reference path and the compiled kernel."""
    n, nx, nu = model.state_dim, model.nx, model.nu
    xn, u, p, T = ca.SX.sym("x_N", n), ca.SX.sym("u", nu), ca.SX.sym("p", model.n_params), ca.SX.sym("T")
    if prediction == "linear":
        A_lin, B_lin = model.linearisation(p)
        xdot = ca.mtimes(A_lin, xn) + ca.mtimes(B_lin, u)
    else:
        xdot = model.dynamics(xn, u, p)
    x_next = xn[:nx] + T * xdot
    return ca.Function("costate_step", [xn, u, p, T],
                       [ca.densify(x_next), ca.densify(ca.jacobian(x_next, xn)), ca.densify(ca.jacobian(x_next, u))])
