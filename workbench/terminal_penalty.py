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

Module layout: :mod:`workbench.certificates.team` (the team's linear algebra, sampling),
``continuous``, ``mean_square``, ``checks``, ``diagnosis`` (why not, in words), ``large`` (large
teams), ``result`` (the result objects).  This module is the entry point and re-exports the
names the back-ends and studies import.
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

__all__ = ["ATTACKERS", "DIRECT_MAX", "FORMULATIONS", "MARGIN", "P_MAX", "STRUCTURES", "Synthesis", "TerminalPenalty",
           "attack_dominance_reason", "certify_margin", "discretise", "game_riccati", "game_riccati_discrete",
           "globalise_gain", "lift", "listeners", "localise_gain", "selection", "stabilisability_reason", "stacked",
           "stacked_sparse", "status_words", "structural_reason", "synthesise", "synthesise_problem",
           "terminal_penalty", "verify"]

FORMULATIONS = ("mean-square", "continuous")
#: Largest team solved as one centralised SDP by :func:`terminal_penalty`.
DIRECT_MAX = 20
#: Size of the representative team for larger teams.
REPRESENTATIVE = 8
#: Largest team on which a mapped certificate is re-verified.
VERIFY_MAX = 100
#: Default margin tau of the SDP (units of Q).
MARGIN = 1e-2
#: Bound P_i <= P_MAX I (i.e. X_i >= I / P_MAX): a larger P is numerically meaningless and
#: signals that the inequality is only approached at P -> infinity.
P_MAX = 1e4
#: Seed of the Monte-Carlo check (a fixed seed: the same certificate gives the same bytes).
MC_SEED = 20240611
_STATUS_WORDS = STATUS_WORDS


#: Largest team of each route (dense or centralised SDPs grow like (4M)^3 and beyond): the
#: centralised ("full") LMIs are dense, the mean-square one with one full X block per attacked
#: robot (8.6 s at M = 4), the continuous one 5.8 s at M = 6; the block-diagonal direct SDP
#: is sparse (Clarabel's chordal decomposition) and takes about 4 s at M = 20.
ROUTE_MAX = {("full", "mean-square"): 4, ("full", "continuous"): 8, ("block", "mean-square"): 60,
             ("block", "continuous"): 100}


def check_route(robots: int, *, structure: str = "block", formulation: str = "mean-square",
                attacker: str = "worst") -> None:
    """Raise a one-line :class:`ConfigError` when the chosen route cannot handle the input."""
    _check_choice("formulation", formulation, FORMULATIONS)
    _check_choice("structure", structure, STRUCTURES)
    _check_choice("attacker", attacker, ATTACKERS)
    limit = ROUTE_MAX[(structure, formulation)]
    if robots > limit:
        raise ConfigError("--robots", f"the {structure} {formulation} LMI is solved as one SDP for at most {limit} "
                          f"robots, got {robots}; use a smaller team" + (" or --structure block" if structure == "full"
                                                                          else ""))
    if attacker == "fixed" and structure == "full" and formulation == "mean-square":
        raise ConfigError("--attacker", "fixed is supported with --structure block for the mean-square formulation "
                          "(or use --formulation continuous)")


def _check_choice(name, value, allowed):
    if value not in allowed:
        raise ConfigError(name, f"must be one of {', '.join(allowed)}; got {value!r}")


def synthesise(A_n, B, coupling, Q_block, R_s, R_a, beta, *, formulation: str = "mean-square", step: float = 0.05,
               structure: str = "block", attacker: str = "worst", attack_gain=None, margin: float = MARGIN,
               p_max: float = P_MAX, roles=None, solver_options: dict | None = None, mc_paths: int = _checks.MC_PATHS,
               mc_seed: int = MC_SEED) -> Synthesis:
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
    """
    _check_choice("formulation", formulation, FORMULATIONS)
    _check_choice("structure", structure, STRUCTURES)
    _check_choice("attacker", attacker, ATTACKERS)
    m, _, n = A_n.shape
    beta = np.asarray(beta, float)
    team = SampledTeam.build(A_n, B, coupling, Q_block, R_s, R_a, beta, step)
    if formulation == "continuous":
        syn = synthesise_continuous(A_n, B, coupling, Q_block, R_s, R_a, beta, structure=structure, attacker=attacker,
                                    attack_gain=attack_gain, margin=margin, p_max=p_max, roles=roles,
                                    solver_options=solver_options)
    else:
        Kfix = None
        if attacker == "fixed":
            Kfix = np.kron(np.eye(m), np.asarray(attack_gain, float).reshape(2, 4))
        syn = synthesise_mean_square(team, n, structure=structure, attacker=attacker, attack_gain=Kfix, margin=margin,
                                     p_max=p_max, roles=roles, solver_options=solver_options)
    if not syn.inequality_holds:
        return syn
    return _sampled_checks(syn, team, mc_paths=mc_paths, mc_seed=mc_seed)


def _sampled_checks(syn: Synthesis, team: SampledTeam, *, mc_paths: int, mc_seed: int) -> Synthesis:
    """Add the mean-square radius and the Monte-Carlo decay; fail the certificate if rho >= 1."""
    beta = team.beta
    rho, S = _checks.mean_square_radius(team.Ad, team.Bd, syn.K_s_global, syn.K_a_global, beta, return_vector=True)
    out = {"mean_square_radius": rho}
    out.update(_checks.mc_decay_rate(team.Ad, team.Bd, syn.K_s_global, syn.K_a_global, beta,
                                     np.random.default_rng(mc_seed), paths=mc_paths, start=S))
    tol = 1e-8 * rho  # a deterministic loop (beta = 0 or 1) has a zero-width interval
    out["mc_agrees"] = bool(out["mc_decay_low"] - tol <= rho <= out["mc_decay_high"] + tol)
    full = syn.extra.get("K_a_full_information")
    if full is not None and syn.structure == "block" and np.any(beta > 0):
        out["mean_square_radius_full_attacker"] = _checks.mean_square_radius(team.Ad, team.Bd, syn.K_s_global, full,
                                                                             beta)
    worst = max(rho, out.get("mean_square_radius_full_attacker", 0.0))
    feasible, reason = syn.feasible, syn.reason
    if feasible and not worst < 1:
        feasible = False
        which = ("with the certificate's K_s and worst-case K_a" if rho >= 1 else
                 "with the certificate's K_s and the full-information worst-case attacker")
        reason = (f"the {syn.formulation} inequality holds (lambda_max {syn.residuals.get('lmi_max_eig', np.nan):.3g}), "
                  f"but the sampled plant contradicts it: the mean-square radius of the linearised sampled loop "
                  f"{which} is {worst:.3g} >= 1 (Monte Carlo {out['mc_decay_rate']:.3g} per step)")
    return replace(syn, feasible=feasible, reason=reason, checks=out)


def synthesise_problem(problem, *, formulation: str = "mean-square", structure: str = "block", attacker: str = "worst",
                       margin: float = MARGIN, t: float = 0.0, roles=None, closed_loop: bool = True) -> Synthesis:
    """:func:`synthesise` on ``problem``'s linearisation at time ``t``, structural reasons first,
    then the nonlinear closed-loop check (``closed_loop``)."""
    _check_choice("formulation", formulation, FORMULATIONS)
    _check_choice("structure", structure, STRUCTURES)
    _check_choice("attacker", attacker, ATTACKERS)
    A_n, B = problem.linearise(t)
    coupling = problem.coupling(t)
    beta = problem.beta
    c = problem.costs
    why = attack_dominance_reason(c.R_s, c.R_a, beta, None) if attacker == "worst" else ""
    if why:
        m, _, n = A_n.shape
        return Synthesis(False, why, "structural", np.full((m, 4, 4), np.nan), np.zeros((m, 2, n)),
                         np.zeros((m, 2, n)), None, 0.0, {}, 0.0, structure, "worst-case attacker",
                         formulation=formulation)
    gain = problem.attack.gain if attacker == "fixed" else None
    syn = synthesise(A_n, B, coupling, c.Q_block, c.R_s, c.R_a, beta, formulation=formulation,
                     step=problem.timing.control_interval, structure=structure, attacker=attacker, attack_gain=gain,
                     margin=margin, roles=roles)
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
    of the linearisation at t = 0.  Small teams (M <= DIRECT_MAX, or a custom graph) are
    certified by one SDP; larger paper/chain/ring teams use a representative team of
    REPRESENTATIVE robots whose P_i are mapped by role and re-verified on the full team when
    M <= VERIFY_MAX.  When no certificate exists, P falls back to the defence-only (beta = 0)
    certificate of the same formulation (its K_s, and K_a = None), ``feasible`` is False and
    ``reason`` says why.
    """
    return _cached(problem)


#: Interior role of the chain-like presets: robots HEAD.. M-2 share one certificate.
HEAD = 3


def role_map(m: int, m_rep: int = REPRESENTATIVE) -> np.ndarray:
    """Representative robot of each robot of a team of ``m`` [M]: i for i < HEAD, the shared
    interior role HEAD for HEAD <= i < M - 1, and the representative tail m_rep - 1 for i = M - 1."""
    i = np.arange(m)
    return np.where(i < HEAD, i, np.where(i == m - 1, m_rep - 1, HEAD))


def _details(syn: Synthesis, **extra) -> dict:
    d = {"formulation": syn.formulation, "status": syn.status, "solve_ms": syn.solve_ms, "tau_P": syn.tau,
         "inequality_holds": syn.inequality_holds, **syn.residuals, **syn.checks}
    d.update(extra)
    return d


@lru_cache(maxsize=64)
def _cached(problem) -> TerminalPenalty:
    m = problem.robots
    rep = m
    if m > DIRECT_MAX and problem.graph.preset in ("paper", "chain", "ring"):
        rep = REPRESENTATIVE
    small = problem if rep == m else _representative(problem, rep)
    roles = None if rep == m else role_map(rep, rep)
    syn = synthesise_problem(small, roles=roles, closed_loop=rep == m)
    note = (f"mean-square LMI of the sampled plant (T = {problem.timing.control_interval:g} s; block-diagonal "
            f"X = P^-1, graph-structured K_s, worst-case attacker) on M = {small.robots}")
    if roles is not None:
        note += f" with robots {HEAD}..{rep - 2} sharing one P (shift-invariant interior)"
    fallback = ""
    P_small, K_s_small, K_a_small = syn.P, syn.K_s, syn.K_a
    if not syn.feasible:
        defence = synthesise_problem(_with_beta(small, 0.0), roles=roles, closed_loop=rep == m)
        K_a_small = None
        if defence.feasible:
            P_small, K_s_small = defence.P, defence.K_s
            fallback = ("; infeasible, so P and K_s are the defence-only (beta = 0) certificate's, which does not hold "
                        "against the attack (K_a = None)")
        else:
            P_small = np.broadcast_to(np.eye(4), (small.robots, 4, 4)).copy()
            K_s_small = None
            fallback = "; infeasible even without attack, so P = I (no certificate; K_s = K_a = None)"
    details = _details(syn, mode="direct" if rep == m else "representative", team_solved=small.robots)
    if rep == m:
        return TerminalPenalty(P_small, syn.feasible, syn.reason, note + fallback, details, K_s_small, K_a_small,
                               None, syn.tau)
    role = role_map(m, rep)
    P = P_small[role]
    K_s = None if K_s_small is None else K_s_small[role]
    K_a = None if K_a_small is None else K_a_small[role]
    feasible, reason = syn.feasible, syn.reason
    note += f", mapped to M = {m} by role (robot i -> i for i < {HEAD}, {HEAD} inside, {rep - 1} for the last)"
    details["role_map"] = f"i<{HEAD}: i; {HEAD}<=i<M-1: {HEAD}; M-1: {rep - 1}"
    if syn.feasible and m <= VERIFY_MAX:
        A_n, B = problem.linearise(0.0)
        c = problem.costs
        team = SampledTeam.build(A_n, B, problem.coupling(0.0), c.Q_block, c.R_s, c.R_a, problem.beta,
                                 problem.timing.control_interval)
        from .certificates.mean_square import verify as ms_verify

        res, _ = ms_verify(team, P, globalise_gain(K_s, problem.coupling(0.0)))
        details.update({f"full_{k}": v for k, v in res.items()})
        feasible = bool(res["lmi_max_eig"] < 0)
        details["tau_P"] = 0.5 * -res["lmi_max_eig"] if feasible else 0.0
        note += "; verified on the full team" if feasible else "; the mapped certificate FAILS on the full team"
        if not feasible:
            reason = (f"the representative certificate does not extend to M = {m} (lambda_max of the sampled "
                      f"inequality {res['lmi_max_eig']:.3g})")
        return TerminalPenalty(P, feasible, reason, note + fallback, details, K_s, K_a, None, details["tau_P"])
    if syn.feasible:
        # Unverified is not certified.
        feasible = False
        reason = (f"no certificate for M = {m}: the representative {rep}-robot certificate is not verified on teams "
                  f"larger than {VERIFY_MAX}")
        note += f"; not verified on the full team (M > {VERIFY_MAX}), P is the representative team's by role"
    return TerminalPenalty(P, feasible, reason, note + fallback, details, K_s, K_a, None, syn.tau)


def _representative(problem, m_rep: int):
    return problem.replace(robots=m_rep, attack=replace(problem.attack, probability=float(np.max(problem.beta))))


def _with_beta(problem, beta: float):
    return problem.replace(attack=replace(problem.attack, probability=float(beta)))
