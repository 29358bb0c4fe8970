r"""Terminal penalties P_i by LMI synthesis: one source for every back-end, cached per problem.

:func:`terminal_penalty` (called in every back-end's ``reset``) returns P_i [M, 4, 4] in the
units of the back-ends' horizon cost J_i (the stage cost integrated over time), the defence and
worst-case attack gains K_s, K_a [M, 2, n] on x_{N_i} that the certificate holds for, whether
it holds, and why not.  Two formulations (``workbench lmi --formulation``):

``mean-square`` (default)
    The condition for the **sampled** plant: zero-order hold over the control interval T, the
    activation beta_{t,i} ~ Bernoulli(beta_i) drawn once per step, independent across robots,
    the worst-case (full-information) attacker, E[V(x_{k+1})] - V(x_k) <= -(stage cost over the
    step), block-diagonal P.  Derived step by step in :mod:`workbench.certificates.mean_square`.
``continuous``
    The paper's inequality (eq. ``Lyapunov-equation``), the attack replaced by its mean
    beta K_a (:mod:`workbench.certificates.continuous`).  Kept for comparison: the sampled
    plant can contradict it (at the paper's beta = 0.1, 2 robots, the mean-square radius of its
    sampled loop is 1.32 >= 1).

Every result is re-checked without trusting the solver (:mod:`workbench.certificates.checks`):
the inequality recomputed from the returned matrices, the spectral radius of the sampled
loop's second-moment operator (``mean_square_radius``, required < 1), a Monte-Carlo estimate
of its decay (``mc_decay_rate``) and a short run of the nonlinear plant with u_s = K_s x_{N_i}
(``closed_loop_*``).  ``feasible`` is True only when all of them pass.

Routes (``route``): ``direct``, one SDP through cvxpy (Clarabel decomposes it), up to
DIRECT_MAX = 20 robots by default; ``decomposed``, the decomposition of
:mod:`workbench.certificates.large` built for Clarabel directly, with a check on the full
team (sparse pivots, no decomposition), up to LARGE_MAX = 1000 robots.  On tree-like graphs
(chain, paper graph) the decomposition is exact (Agler); on graphs with cycles (ring) the
couplings that close a cycle get their own cliques instead of the fill-in of a chordal
extension: sufficient, not necessary, and the full-team check decides (the JSON records
``decomposition`` and ``full_team_check``).  Both mean-square routes read NX and NU from the
matrices, as the continuous formulation does (the kinematic unicycle certifies on each).
The block-diagonal P has to grow with the team (its largest eigenvalue grows about linearly
with the number of robots, faster around a ring than along a chain), so ``P_MAX`` leaves room
for the largest team the route accepts; ``costs.terminal_bound`` (``lmi --p-max``) sets
another.  With an attack, the best-response attack gain to such a P can destabilise the sampled
loop, which the radius check reports: not a certificate of the attacked loop.  Times, memory
and the eigenvalues measured per team size: docs/measurements.md section 4.

Module layout: :mod:`workbench.certificates.team` (the team's linear algebra, sampling),
``sdp`` (sparse affine LMIs), ``continuous``, ``mean_square``, ``large``, ``checks``,
``feedback``, ``diagnosis`` (why not, in words), ``result`` (the result objects).  This module
is the entry point and re-exports the names the back-ends and studies import.
"""

from __future__ import annotations

from dataclasses import replace
from functools import lru_cache

import numpy as np

from .certificates import checks as _checks
from .certificates.continuous import ATTACKERS, STRUCTURES, certify_margin, game_riccati, synthesise_continuous, verify
from .certificates.diagnosis import (STATUS_WORDS, attack_dominance_reason, fmt as _fmt, stabilisability_reason,
                                     status_words, structural_reason)
from .certificates.mean_square import SampledTeam, game_riccati_discrete, sampled_attack_reason, synthesise_mean_square
from .certificates.result import Synthesis, TerminalPenalty
from .certificates.team import (blockdiag as _blockdiag, discretise, globalise_gain, lift, listeners, localise_gain,
                                selection, stacked, stacked_sparse, truncation)
from .errors import ConfigError
from .problem import Costs

__all__ = ["ATTACKERS", "DIRECT_MAX", "FORMULATIONS", "LARGE_MAX", "MARGIN", "P_MAX", "ROUTES", "STRUCTURES",
           "Synthesis", "TerminalPenalty", "check_route", "resolve_route",
           "attack_dominance_reason", "certify_margin", "discretise", "game_riccati", "game_riccati_discrete",
           "globalise_gain", "lift", "listeners", "localise_gain", "selection", "stabilisability_reason", "stacked",
           "stacked_sparse", "status_words", "structural_reason", "synthesise", "synthesise_problem",
           "terminal_penalty", "verify"]

FORMULATIONS = ("mean-square", "continuous")
#: ``direct``: one SDP through cvxpy (Clarabel decomposes it); ``decomposed``: the chordal
#: decomposition of :mod:`workbench.certificates.large` with a full-team check (block
#: structure, mean-square, worst-case attacker); ``auto``: direct up to DIRECT_MAX robots.
ROUTES = ("auto", "direct", "decomposed")
#: Largest team solved as one SDP by the ``auto`` route.
DIRECT_MAX = 20
#: Largest team certified by :func:`terminal_penalty` (the decomposed route: about 75 s and
#: 1.2 GB at 1000 robots on a chain); larger teams get robot-local penalties, not certified.
LARGE_MAX = 1000
#: Default margin tau of the SDP (units of Q).
MARGIN = 1e-2
#: Bound P_i <= P_MAX I (i.e. X_i >= I / P_MAX) by default: a P at the bound usually signals
#: that the inequality is only approached at P -> infinity, but lambda_max(P) of a long team
#: grows with the team (module docstring), hence 1e5; ``costs.terminal_bound`` of a problem
#: holds it (this is its default, defined there), the ``p_max`` argument and ``lmi --p-max``.
P_MAX = Costs.__dataclass_fields__["terminal_bound"].default
#: Seed of the Monte-Carlo check (a fixed seed: the same certificate gives the same bytes).
MC_SEED = 20240611
_STATUS_WORDS = STATUS_WORDS


#: Largest team of each route (dense or centralised SDPs grow like (4M)^3 and beyond): the
#: centralised ("full") LMIs are dense, the mean-square one with one full X block per attacked
#: robot; the block-diagonal direct SDP is sparse (Clarabel's chordal decomposition).  The
#: times behind these bounds are in docs/measurements.md (certificates).
ROUTE_MAX = {("full", "mean-square"): 4, ("full", "continuous"): 8, ("block", "mean-square"): 60,
             ("block", "continuous"): 100, ("decomposed", "mean-square"): LARGE_MAX}


def resolve_route(robots: int, *, structure: str = "block", formulation: str = "mean-square",
                  attacker: str = "worst", route: str = "auto") -> str:
    """``direct`` or ``decomposed`` for these settings, or a one-line :class:`ConfigError` when
    the route cannot handle them (team too large, or a setting the route does not support)."""
    _check_choice("formulation", formulation, FORMULATIONS)
    _check_choice("structure", structure, STRUCTURES)
    _check_choice("attacker", attacker, ATTACKERS)
    _check_choice("route", route, ROUTES)
    decomposable = structure == "block" and formulation == "mean-square" and attacker == "worst"
    if route == "decomposed" and not decomposable:
        raise ConfigError("--route", "decomposed needs --structure block, --formulation mean-square and --attacker "
                          "worst; use --route direct")
    chosen = route if route != "auto" else ("decomposed" if decomposable and robots > DIRECT_MAX else "direct")
    key = ("decomposed", formulation) if chosen == "decomposed" else (structure, formulation)
    limit = ROUTE_MAX[key]
    if robots > limit:
        what = "the decomposed route" if chosen == "decomposed" else f"the {structure} {formulation} LMI as one SDP"
        hint = (" or --structure block" if structure == "full" else
                " or --route decomposed" if decomposable and chosen == "direct" else "")
        raise ConfigError("--robots", f"{what} handles at most {limit} robots, got {robots}; use a smaller team{hint}")
    if attacker == "fixed" and structure == "full" and formulation == "mean-square":
        raise ConfigError("--attacker", "fixed is supported with --structure block for the mean-square formulation "
                          "(or use --formulation continuous)")
    return chosen


def check_route(robots: int, **kw) -> None:
    """:func:`resolve_route`, for validation only."""
    resolve_route(robots, **kw)
def _check_choice(name, value, allowed):
    if value not in allowed:
        raise ConfigError(name, f"must be one of {', '.join(allowed)}; got {value!r}")


def synthesise(A_n, B, coupling, Q_block, R_s, R_a, beta, *, formulation: str = "mean-square", step: float = 0.05,
               structure: str = "block", attacker: str = "worst", attack_gain=None, margin: float = MARGIN,
               p_max: float = P_MAX, roles=None, solver_options: dict | None = None, mc_paths: int = _checks.MC_PATHS,
               mc_seed: int = MC_SEED, route: str = "auto") -> Synthesis:
    """Synthesise and check a certificate (matrix level; :func:`synthesise_problem` adds the
    nonlinear closed-loop check).

    Parameters
    ----------
    A_n : array [M, 4, n]
        A_{N_i}.
    B : array [M, 4, 2]
        B_i.
    coupling : Coupling
        Neighbour structure of the linearisation.
    Q_block : array [4, 4]
        Per-robot block of Q_i (Q_i = I_{K+1} kron Q_block).
    R_s, R_a : array [2, 2]
    beta : array [M]
        beta_i.
    formulation : {"mean-square", "continuous"}
        See the module docstring.
    step : float
        T [s], the hold of the input and of the activation (``timing.control_interval``).
    structure : {"block", "full"}
        ``block``: X = blockdiag(X_i), Y_s graph-structured (the distributed certificate).
        ``full``: dense X and Y_s (centralised; comparable with the game Riccati equations).
    attacker : {"worst", "fixed"}
        ``worst``: the worst case over every attack.  ``fixed``: K_a = ``attack_gain`` [2, 4] on
        x_i (a certificate against that attacker only, labelled so).
    margin : float
        tau used inside the SDP.
    p_max : float
        Bound P_i <= p_max I (X_i >= I / p_max), so that "feasible" means a usable P.
    roles : int array [M], optional
        Robots with equal role share one X_i (block structure only).
    mc_paths, mc_seed : int
        Monte-Carlo check: number of paths and seed of its Generator.
    route : {"auto", "direct", "decomposed"}
        See ``ROUTES``.
    """
    m, nx, n = A_n.shape
    nu = B.shape[2]
    for name, value in (("margin", margin), ("p_max", p_max)):
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    chosen = resolve_route(m, structure=structure, formulation=formulation, attacker=attacker, route=route)
    beta = np.asarray(beta, float)
    team = SampledTeam.build(A_n, B, coupling, Q_block, R_s, R_a, beta, step)
    if formulation == "continuous":
        syn = synthesise_continuous(A_n, B, coupling, Q_block, R_s, R_a, beta, structure=structure, attacker=attacker,
                                    attack_gain=attack_gain, margin=margin, p_max=p_max, roles=roles,
                                    solver_options=solver_options)
    elif chosen == "decomposed":
        from .certificates.large import synthesise_large

        syn = synthesise_large(team, n, margin=margin, p_max=p_max, solver_options=solver_options)
    else:
        Kfix = None
        if attacker == "fixed":
            Kfix = np.kron(np.eye(m), np.asarray(attack_gain, float).reshape(nu, nx))
        syn = synthesise_mean_square(team, n, structure=structure, attacker=attacker, attack_gain=Kfix, margin=margin,
                                     p_max=p_max, roles=roles, solver_options=solver_options)
    if not syn.inequality_holds:
        if p_max != P_MAX and f"p_max = {p_max:g}" not in syn.reason:
            cause = f", below the default {P_MAX:g}: the bound can be the cause" if p_max < P_MAX else ""
            syn = replace(syn, reason=f"{syn.reason} (with the bound P_i <= p_max I, p_max = {p_max:g}{cause})")
        return syn
    return _sampled_checks(syn, team, mc_paths=mc_paths, mc_seed=mc_seed)


def _sampled_checks(syn: Synthesis, team: SampledTeam, *, mc_paths: int, mc_seed: int) -> Synthesis:
    """Add the mean-square radius and the Monte-Carlo decay; fail the certificate if rho >= 1.

    Up to ``checks.EXACT_RADIUS_MAX`` states the radius is computed exactly and the Monte Carlo
    starts from its PSD eigenvector (E|x_k|^2 = rho^k exactly); above, rho is bounded by the
    smallest c with L*(P) <= c P (``mean_square_radius`` is then that bound, flagged by
    ``mean_square_radius_is_bound``) and the Monte Carlo measures E V(x_k) from N(0, P^-1),
    whose per-step decay cannot exceed c."""
    beta = team.beta
    full = syn.extra.get("K_a_full_information")
    rng = np.random.default_rng(mc_seed)
    N = team.nx * team.robots
    if N <= _checks.EXACT_RADIUS_MAX:
        rho, S = _checks.mean_square_radius(team.Ad, team.Bd, syn.K_s_global, syn.K_a_global, beta, return_vector=True)
        out = {"mean_square_radius": rho, "mean_square_radius_is_bound": False}
        out.update(_checks.mc_decay_rate(team.Ad, team.Bd, syn.K_s_global, syn.K_a_global, beta, rng, paths=mc_paths,
                                         start=S))
        tol = 1e-8 * rho  # a deterministic loop (beta = 0 or 1) has a zero-width interval
        out["mc_agrees"] = bool(out["mc_decay_low"] - tol <= rho <= out["mc_decay_high"] + tol)
        if full is not None and syn.structure == "block" and np.any(beta > 0):
            out["mean_square_radius_full_attacker"] = _checks.mean_square_radius(team.Ad, team.Bd, syn.K_s_global,
                                                                                 full, beta)
    else:
        from .certificates import large

        rho = large.radius_bound(team, syn.P, syn.K_s_global, syn.K_a_global)
        out = {"mean_square_radius": rho, "mean_square_radius_is_bound": True}
        out.update(_checks.mc_decay_rate(team.Ad, team.Bd, syn.K_s_global, syn.K_a_global, beta, rng, paths=mc_paths,
                                         start=np.linalg.inv(syn.P), weight=syn.P))
        out["mc_agrees"] = bool(out["mc_decay_low"] <= rho * (1 + 1e-8))
        if full is not None and np.any(beta > 0):
            out["mean_square_radius_full_attacker"] = large.radius_bound(team, syn.P, syn.K_s_global, full)
    worst = max(rho, out.get("mean_square_radius_full_attacker", 0.0))
    feasible, reason = syn.feasible, syn.reason
    if feasible and not worst < 1:
        feasible = False
        which = ("with the certificate's K_s and worst-case K_a" if rho >= 1 else
                 "with the certificate's K_s and the full-information worst-case attacker")
        holds = f"the {syn.formulation} inequality holds (lambda_max {syn.residuals.get('lmi_max_eig', np.nan):.3g}), "
        if out["mean_square_radius_is_bound"]:
            # a bound >= 1 does not contradict the certificate, and a Monte Carlo from N(0, P^-1)
            # does not bound the radius from below: say "not verified", not "contradicted"
            reason = (holds + f"but the mean-square stability of the linearised sampled loop {which} is not verified: "
                      f"the bound c (L*(P) <= c P) on its mean-square radius is {worst:.3g} >= 1 (Monte Carlo from "
                      f"N(0, P^-1): {out['mc_decay_rate']:.3g} per step, not a bound); the attack gain is the best "
                      "response to P, which a large block-diagonal P (it grows with the team) can make destabilising")
        else:
            reason = (holds + f"but the sampled plant contradicts it: the mean-square radius of the linearised sampled "
                      f"loop {which} is {worst:.3g} >= 1 (Monte Carlo {out['mc_decay_rate']:.3g} per step)")
    return replace(syn, feasible=feasible, reason=reason, checks=out)


def synthesise_problem(problem, *, formulation: str = "mean-square", structure: str = "block", attacker: str = "worst",
                       margin: float = MARGIN, p_max: float | None = None, t: float = 0.0, roles=None,
                       closed_loop: bool = True, route: str = "auto") -> Synthesis:
    """:func:`synthesise` on ``problem``'s linearisation at time ``t``, structural reasons first,
    then the nonlinear closed-loop check (``closed_loop``).  ``p_max`` defaults to the problem's
    ``costs.terminal_bound``."""
    p_max = problem.costs.terminal_bound if p_max is None else p_max
    resolve_route(problem.robots, structure=structure, formulation=formulation, attacker=attacker, route=route)
    A_n, B = problem.linearise(t)
    coupling = problem.coupling(t)
    beta = problem.beta
    c = problem.costs
    why = attack_dominance_reason(c.R_s, c.R_a, beta, None) if attacker == "worst" else ""
    if why:
        m, _, n = A_n.shape
        nx, nu = B.shape[1], B.shape[2]
        return Synthesis(False, why, "structural", np.full((m, nx, nx), np.nan), np.zeros((m, nu, n)),
                         np.zeros((m, nu, n)), None, 0.0, {}, 0.0, structure, "worst-case attacker",
                         formulation=formulation)
    gain = problem.attack.gain_for(problem.robot) if attacker == "fixed" else None
    syn = synthesise(A_n, B, coupling, c.Q_block, c.R_s, c.R_a, beta, formulation=formulation,
                     step=problem.timing.control_interval, structure=structure, attacker=attacker, attack_gain=gain,
                     margin=margin, p_max=p_max, roles=roles, route=route)
    if not syn.inequality_holds and syn.status not in ("optimal", "optimal_inaccurate") and problem.robots <= 40:
        # explain a solver infeasibility structurally when possible (PBH costs O((4M)^3) per mode;
        # the sampled game's value iteration about as much per iteration)
        why = stabilisability_reason(*stacked(A_n, B, coupling))
        if not why and formulation == "mean-square" and attacker == "worst":
            team = SampledTeam.build(A_n, B, coupling, c.Q_block, c.R_s, c.R_a, beta, problem.timing.control_interval)
            why = sampled_attack_reason(team)
        if why:
            syn = replace(syn, reason=why + f" (solver status {syn.status})", status="structural")
    fits = syn.structure == "block" or (syn.K_s_global is not None and
                                        truncation(syn.K_s_global, coupling) + truncation(syn.K_a_global, coupling) == 0)
    if closed_loop and syn.inequality_holds and not fits:
        syn = replace(syn, checks={**syn.checks, "closed_loop_note": "not run: the centralised gains do not fit x_N_i"})
    elif closed_loop and syn.inequality_holds:
        cl = _checks.closed_loop(problem, syn.P, syn.K_s, syn.K_a, margin=syn.tau)
        feasible, reason = syn.feasible, syn.reason
        if feasible and not cl["closed_loop_ok"]:
            feasible = False
            reason = (f"the certificate holds on the linearisation, but the nonlinear sampled plant rejects its gains: "
                      f"from initial errors of 1e-3, V decays at {cl['closed_loop_rate']:.4g} per step "
                      f"(status {cl['closed_loop_status']}), slower than half the certified rate "
                      f"({cl['closed_loop_bound']:.4g})")
        syn = replace(syn, feasible=feasible, reason=reason, checks={**syn.checks, **cl})
    return syn


# ----------------------------------------------------------------------------- back-end entry
def terminal_penalty(problem) -> TerminalPenalty:
    """Terminal penalties of ``problem`` (cached per problem; see the module docstring).

    The mean-square certificate (block-diagonal P, graph-structured K_s, worst-case attacker)
    of the linearisation at t = 0, by the ``auto`` route: one SDP up to DIRECT_MAX robots, the
    chordal decomposition with a full-team check up to LARGE_MAX (any graph).  When no
    certificate exists, P and K_s fall back to the defence-only (beta = 0) certificate of the
    same route (K_a = None), ``feasible`` is False and ``reason`` says why.  Above LARGE_MAX
    the penalties are robot-local (each robot's own sampled LQR, coupling ignored), not
    certified.
    """
    return _cached(problem)


def _details(syn: Synthesis, **extra) -> dict:
    d = {"formulation": syn.formulation, "status": syn.status, "solve_ms": syn.solve_ms, "tau_P": syn.tau,
         "inequality_holds": syn.inequality_holds, **syn.residuals, **syn.checks}
    d.update(extra)
    return {k: v for k, v in d.items() if np.ndim(v) == 0}


@lru_cache(maxsize=64)
def _cached(problem) -> TerminalPenalty:
    m = problem.robots
    T = problem.timing.control_interval
    if m > LARGE_MAX:
        return _robot_local(problem, f"M = {m} is above LARGE_MAX = {LARGE_MAX}, the largest team certified")
    route = resolve_route(m)
    syn = synthesise_problem(problem)
    note = (f"mean-square LMI of the sampled plant (T = {T:g} s; block-diagonal X = P^-1, graph-structured K_s, "
            f"worst-case attacker), {route} route on M = {m}")
    if route == "decomposed":
        note += " (chordal decomposition, checked on the full team)"
    fallback = ""
    P, K_s, K_a = syn.P, syn.K_s, syn.K_a
    if not syn.feasible:
        defence = synthesise_problem(_with_beta(problem, 0.0)) if np.any(problem.beta > 0) else syn
        K_a = None
        if defence.feasible:
            P, K_s = defence.P, defence.K_s
            fallback = ("; infeasible, so P and K_s are the defence-only (beta = 0) certificate's, which does not hold "
                        "against the attack (K_a = None)")
        else:
            local = _robot_local(problem, "")
            P, K_s = local.P, None
            fallback = "; infeasible even without attack, so P is robot-local (no certificate; K_s = K_a = None)"
    details = _details(syn, mode=route, team_solved=m)
    return TerminalPenalty(P, syn.feasible, syn.reason, note + fallback, details, K_s, K_a, None, syn.tau)


def _robot_local(problem, reason: str) -> TerminalPenalty:
    """P_i of each robot's own sampled LQR (A_{N_i}'s own block, the attack ignored): a penalty
    for teams no certificate covers; it certifies nothing about the team."""
    from scipy.linalg import solve_discrete_are

    A_n, B = problem.linearise(0.0)
    T = problem.timing.control_interval
    c = problem.costs
    nx, nu = B.shape[1], B.shape[2]
    unique, inverse = np.unique(np.round(np.concatenate([A_n[:, :, :nx].reshape(len(A_n), -1),
                                                         B.reshape(len(B), -1)], axis=1), 12), axis=0,
                                return_inverse=True)
    Ps = []
    for u in unique:  # one DARE per distinct robot model (a handful), not per robot
        Ai, Bi = u[:nx * nx].reshape(nx, nx), u[nx * nx:].reshape(nx, nu)
        Ad, Bd = discretise(Ai, Bi, T)
        Ps.append(solve_discrete_are(Ad, Bd, T * c.Q_block, T * c.R_s))
    P = np.asarray(Ps)[inverse.ravel()]
    return TerminalPenalty(P, False, reason, "robot-local sampled LQR penalties (not a team certificate)",
                           {"mode": "robot-local"}, None, None, None, 0.0)


def _with_beta(problem, beta: float):
    return problem.replace(attack=replace(problem.attack, probability=float(beta)))
