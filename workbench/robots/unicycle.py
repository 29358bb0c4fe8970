r"""The dynamic unicycle (the paper's robot, the default kind ``unicycle``).

Pose ``q = [p_x, p_y, theta, v]`` (m, m, rad, m/s), inputs relative to the reference
``u = [omega_r - omega_i, a_r - a_i]`` (rad/s, m/s^2):

    dq/dt = [v cos(theta), v sin(theta), omega_r - u_1, a_r - u_2].

Error state (docs/model.md section 2) ``x_i = [R(theta_i) s_i, wrap(theta_r - theta_i), v_r - v_i]``
(broadcast convention; the literal one scales the last two rows by c_i).
"""

from __future__ import annotations

import casadi as ca

from .base import RobotModel


class Unicycle(RobotModel):
    kind = "unicycle"
    pose_names = ("px", "py", "theta", "v")
    pose_units = ("m", "m", "rad", "m/s")
    state_names = ("x1", "x2", "x3", "x4")
    input_names = ("yaw_rate", "acceleration")
    input_units = ("rad/s", "m/s^2")
    #: The paper's destabilising linear attacker (Appendix, "other destabilizing attack policies").
    attack_gain = ((0.5, 1.0, 0.1, 0.5), (0.2, 0.7, 0.3, 1.0))

    def plant(self, q, u_ref, u):
        return ca.vertcat(q[3] * ca.cos(q[2]), q[3] * ca.sin(q[2]), u_ref[0] - u[0], u_ref[1] - u[1])

    def reference_inputs(self, v_r, omega_r, a_r):
        return omega_r, a_r

    def error_rows(self, qi, qr, c, convention):
        dth = ca.atan2(ca.sin(qr[2] - qi[2]), ca.cos(qr[2] - qi[2]))
        dv = qr[3] - qi[3]
        scale = c if convention == "literal" else 1.0
        return [scale * dth, scale * dv]

    def canonical_pose(self, x, v_r, weight, convention):
        if convention == "broadcast":
            return [-x[2], v_r - x[3]]
        known = ca.fabs(weight) > 0
        safe = ca.if_else(known, weight, 1.0)
        return [ca.if_else(known, -x[2] / safe, 0.0), ca.if_else(known, v_r - x[3] / safe, v_r)]

    def _numpy_rows(self, x, q, q_ref):
        x[:, 3] = q_ref[3] - q[:, 3]
