r"""The kinematic unicycle (kind ``kinematic-unicycle``): speed and yaw rate are the inputs.

Pose ``q = [p_x, p_y, theta]`` (m, m, rad), inputs relative to the reference
``u = [omega_r - omega_i, v_r - v_i]`` (rad/s, m/s; the yaw channel first, as for the dynamic
unicycle):

    dq/dt = [(v_r - u_2) cos(theta), (v_r - u_2) sin(theta), omega_r - u_1].

Error state ``x_i = [R(theta_i) s_i, wrap(theta_r - theta_i)]`` (broadcast convention; the
literal one scales the heading row by c_i).  Its error dynamics (docs/model.md section 8) are
not closed in x_{N_i} alone: a neighbour's speed is its own input, v_j = v_r - u_j2; the
controller-side model takes the neighbours at the nominal speed (u_j = 0), and
``ErrorModel.coupled`` keeps their inputs (the exact check of the tests).
"""

from __future__ import annotations

import casadi as ca

from .base import RobotModel


class KinematicUnicycle(RobotModel):
    kind = "kinematic-unicycle"
    pose_names = ("px", "py", "theta")
    pose_units = ("m", "m", "rad")
    state_names = ("x1", "x2", "x3")
    input_names = ("yaw_rate", "speed")
    input_units = ("rad/s", "m/s")
    #: The paper's gain on the states the kinematic unicycle has (its x_4 column dropped).
    attack_gain = ((0.5, 1.0, 0.1), (0.2, 0.7, 0.3))

    def plant(self, q, u_ref, u):
        v = u_ref[1] - u[1]
        return ca.vertcat(v * ca.cos(q[2]), v * ca.sin(q[2]), u_ref[0] - u[0])

    def reference_inputs(self, v_r, omega_r, a_r):
        return omega_r, v_r

    def error_rows(self, qi, qr, c, convention):
        dth = ca.atan2(ca.sin(qr[2] - qi[2]), ca.cos(qr[2] - qi[2]))
        return [(c if convention == "literal" else 1.0) * dth]

    def canonical_pose(self, x, v_r, weight, convention):
        if convention == "broadcast":
            return [-x[2]]
        known = ca.fabs(weight) > 0
        safe = ca.if_else(known, weight, 1.0)
        return [ca.if_else(known, -x[2] / safe, 0.0)]
