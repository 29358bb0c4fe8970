"""Closed-loop simulation on the true plant of the problem's robot model, batched over robots.

Per control step t_k = k t_c (do-mpc style: configure, then ``run``):

1. measure x = h(q, q_r) and gather x_{N_i} (one fancy-indexing op for the whole team);
2. ``u_s = clip(controller.act(obs), defence box)``, timed;
3. ``attack.observe(obs, u_s)`` (a learning attacker learns against the defence just applied),
   then ``u_a = clip(attack(t, x, x_N), attack box)``; ``beta_t`` from the pre-drawn activations;
4. apply ``u = u_s + beta_t u_a`` relative to the reference's nominal inputs (unicycle:
   ``omega_i = omega_r - u_1``, ``a_i = a_r - u_2``), held over t_c, and integrate the plant
   (the robot model's CasADi plant replayed on [M] columns) with RK4 (Z x substeps steps; the
   reference's nominal inputs are evaluated at every RK stage, so a reference segment switch
   inside a step is honoured).

The error ODE is never integrated as the plant (docs/model.md).  A run whose state becomes
non-finite or leaves ``limits.divergence_bound`` stops and is marked ``diverged``.
"""

from __future__ import annotations

import time

import numpy as np

from .attacks import AttackPolicy, NoAttack, draw_activation, make_attack
from .controller import Controller, Observation
from .errors import ConfigError
from .robots import RobotModel, get as robot_model
from .trajectory import Trajectory


def rk4_step(q: np.ndarray, u: np.ndarray, t: float, dt: float, reference,
             robot: RobotModel | None = None) -> np.ndarray:
    """One RK4 step of the plant for all robots: q [M, NQ], u [M, NU] (held), reference at t.

    The stages run entry-major ([NQ, M]: one row per pose coordinate, the replayed plant's
    layout), elementwise the same arithmetic as on [M, NQ]."""
    robot = robot_model() if robot is None else robot
    uT = u.T                                                                     # [NU, M]
    plant, nominal = robot.plant_rows, robot.reference_inputs
    u0, uh, u1 = (nominal(*reference.inputs(tau)) for tau in (t, t + dt / 2, t + dt))   # stages 1, 2-3, 4
    qT = q.T                                                                     # [NQ, M]
    k1 = plant(qT, u0, uT)
    k2 = plant(qT + dt / 2 * k1, uh, uT)
    k3 = plant(qT + dt / 2 * k2, uh, uT)
    k4 = plant(qT + dt * k3, u1, uT)
    return np.ascontiguousarray((qT + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)).T)


class Simulator:
    """Closed loop of one problem, one controller and one attack.

    Parameters
    ----------
    problem : Problem
    controller : Controller
    attack : AttackPolicy, optional
        Default: built from ``problem.attack``.
    """

    def __init__(self, problem, controller: Controller | None, attack: AttackPolicy | None = None):
        self.problem = problem
        self.controller = controller
        self.attack = attack if attack is not None else make_attack(problem.attack)

    # ------------------------------------------------------------------ one step, for callers that drive the loop
    def observe(self, q: np.ndarray, t: float, step: int = 0) -> Observation:
        """The observation at time ``t`` of the poses ``q`` [M, NQ]: x = h(q, q_r) [M, NX] and
        x_N [M, n] (what :meth:`run` hands the controller at control step ``step``)."""
        p = self.problem
        coupling = p.coupling(t)
        x = p.robot.error_state(q, p.reference.sample(t).q, coupling, p.convention)      # [M, NX]
        return Observation(t, step, x, coupling.gather(x), p.model_parameters(t), coupling, p.beta)

    def advance(self, q: np.ndarray, u: np.ndarray, t: float) -> np.ndarray:
        """The poses one control interval after ``t`` with the input ``u`` [M, NU] held (RK4)."""
        p = self.problem
        timing = p.timing
        h = timing.step / timing.substeps
        tau = t
        for _ in range(timing.control_steps * timing.substeps):
            q = rk4_step(q, u, tau, h, p.reference, p.robot)
            tau += h
        return q

    def run(self, rng: np.random.Generator, *, initial_state: np.ndarray | None = None,
            activation: np.ndarray | None = None) -> Trajectory:
        """Simulate one run.

        Random numbers are drawn from ``rng`` in a fixed order: initial state, activation
        sequence, attack parameters, then controller.  Passing ``initial_state`` and
        ``activation`` explicitly (as a study cell does, to give every controller the same
        ones) skips their draws.
        """
        p = self.problem
        timing = p.timing
        n = timing.n_control
        m = p.robots
        q = p.initial_state(rng) if initial_state is None else np.array(initial_state, float)
        beta = p.beta
        act = draw_activation(rng, beta, n) if activation is None else np.asarray(activation, bool)
        if act.shape != (n, m):
            raise ValueError(f"activation: expected shape ({n}, {m}), got {act.shape}")
        self.attack.reset(p, np.random.default_rng(rng.integers(2**63)))
        self.controller.reset(p, np.random.default_rng(rng.integers(2**63)))

        dim, robot = p.neighbourhood_dim, p.robot
        nq, nx, nu = robot.NQ, robot.NX, robot.NU
        t_grid = np.arange(n + 1) * timing.control_interval
        qs, xs, xns = np.zeros((n + 1, m, nq)), np.zeros((n + 1, m, nx)), np.zeros((n + 1, m, dim))
        q_ref = np.zeros((n + 1, 4))
        u_s, u_a, r = np.zeros((n, m, nu)), np.zeros((n, m, nu)), np.zeros((n, m))
        compute = np.zeros(n)
        box_s, box_a = p.limits.defence_box, p.limits.attack_box
        Q, R_s, R_a = p.Q, p.costs.R_s, p.costs.R_a
        status, diverged_at, reason = "ok", float("nan"), ""
        last = n
        for k in range(n + 1):
            t = t_grid[k]
            coupling = p.coupling(t)
            ref = p.reference.sample(t)
            x = robot.error_state(q, ref.q, coupling, p.convention)             # [M, NX]
            x_n = coupling.gather(x)                                             # [M, n]
            qs[k], xs[k], xns[k], q_ref[k] = q, x, x_n, ref.q
            if not (np.isfinite(q).all() and np.isfinite(x).all()):
                status, diverged_at, reason, last = "diverged", t, "state not finite", k
                break
            if np.abs(x).max() > p.limits.divergence_bound:
                status, diverged_at, reason, last = "diverged", t, f"|x| > {p.limits.divergence_bound}", k
                break
            if k == n:
                break
            obs = Observation(t, k, x, x_n, p.model_parameters(t), coupling, beta)
            start = time.perf_counter()
            us = self.controller.act(obs)
            compute[k] = time.perf_counter() - start
            if np.shape(us) != (m, nu):  # a plug-in's wrong shape would otherwise broadcast silently or fail deep
                raise ConfigError("controller", f"{type(self.controller).__name__}.act returned shape "
                                                f"{np.shape(us)}; expected ({m}, {nu}) = (robots, inputs)")
            if not np.isfinite(us).all():
                status, diverged_at, reason, last = "diverged", t, "controller output not finite", k
                break
            us = np.clip(us, -box_s, box_s)                                      # [M, NU]
            self.attack.observe(obs, us)
            ua = np.clip(self.attack(t, x, x_n), -box_a, box_a)                  # [M, NU]
            bt = act[k]
            u_s[k], u_a[k] = us, ua
            r[k] = (np.einsum("ma,ab,mb->m", x_n, Q, x_n) + np.einsum("ma,ab,mb->m", us, R_s, us)
                    - bt * np.einsum("ma,ab,mb->m", ua, R_a, ua))
            q = self.advance(q, us + bt[:, None] * ua, t)
        # States for samples 0 .. last (the diverging one included), inputs for 0 .. last - 1.
        k = last
        traj = Trajectory(t_grid[:k + 1], qs[:k + 1], xs[:k + 1], xns[:k + 1], q_ref[:k + 1],
                          u_s[:k], u_a[:k], act[:k].astype(float), r[:k], compute[:k],
                          status, diverged_at, reason, self.controller.summary(), robot.pose_names)
        return traj


def simulate(problem, controller: Controller, rng: np.random.Generator, attack: AttackPolicy | None = None,
             **kwargs) -> Trajectory:
    """Shorthand for ``Simulator(problem, controller, attack).run(rng, **kwargs)``."""
    return Simulator(problem, controller, attack).run(rng, **kwargs)
