"""A user's own controller, run next to a built-in one on the same problem.

A back-end subclasses ``workbench.Controller``: ``reset(problem, rng)`` once per run, ``act(obs)``
every control step (return the defence u_s [M, 2]; the simulator clips it to the defence box).
``feedback(obs)`` is optional: a side-effect-free state-feedback law lets an adversary predict it.

Run:  python examples/custom_controller.py [--duration 20]
"""

from __future__ import annotations

import argparse

import numpy as np

from solvers import make_controller, register
from workbench import AttackSpec, Controller, Problem, Reference, Timing, evaluate, simulate


class ProportionalController(Controller):
    """u_s,i = K x_i with one fixed gain for every robot (no learning, no model)."""

    name = "proportional"

    def __init__(self, *, heading_gain: float = 1.5, speed_gain: float = 1.0, lateral_gain: float = 0.8):
        super().__init__()
        # dx_3 = u_1 and dx_4 = u_2 (docs/model.md), while the lateral error x_2 is driven by x_3
        # and the along-track error x_1 by x_4: so u_1 damps x_3 and x_2, u_2 damps x_4 and x_1.
        self.gain = -np.array([[0.0, lateral_gain, heading_gain, 0.0],
                               [speed_gain, 0.0, 0.0, speed_gain]])

    def reset(self, problem, rng):
        self.problem = problem

    def act(self, obs):
        return obs.x @ self.gain.T                                                # [M, 2]

    def feedback(self, obs):
        return self.act(obs)


register("proportional", __name__, "ProportionalController")


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=20.0)
    args = parser.parse_args(argv)
    problem = Problem(robots=4, reference=Reference(kind="circle", radius=3.0),
                      timing=Timing(duration=args.duration),
                      attack=AttackSpec(model="linear", probability=0.5))
    results = {}
    for name in ("proportional", "lqr"):
        trajectory = simulate(problem, make_controller(name), np.random.default_rng(1))
        results[name] = evaluate(trajectory)
        m = results[name]
        print(f"{name:>12}: status {m.status}, IAE {m.iae:.3f}, J_c {m.jc:.3f}")
    return results


if __name__ == "__main__":
    main()
