"""Plant models a client can integrate itself in the closed loop (``Client.drive``)."""

from __future__ import annotations

import math


class RotationPlant:
    """The paper's nonlinear plant (Eq. 17): q' = R(alpha(q)) f0 u on the unit square.

    ``rk4`` has the ``plant_step(state, control, dt)`` signature of ``Client.drive``."""

    def __init__(self, alpha_max: float = math.pi / 2):
        self.alpha_max = alpha_max

    def alpha(self, q):
        d = math.hypot(q[0] - 0.5, q[1] - 0.5)
        return 2.0 * self.alpha_max * (0.5 - d) if d < 0.5 else 0.0

    def velocity(self, q, u):
        x, y = u[0] - u[2], u[1] - u[3]  # f0 u
        a = self.alpha(q)
        c, s = math.cos(a), math.sin(a)
        return [c * x - s * y, s * x + c * y]

    def rk4(self, q, u, dt):
        """One classical RK4 step with the control held constant."""
        k1 = self.velocity(q, u)
        k2 = self.velocity([q[i] + 0.5 * dt * k1[i] for i in range(2)], u)
        k3 = self.velocity([q[i] + 0.5 * dt * k2[i] for i in range(2)], u)
        k4 = self.velocity([q[i] + dt * k3[i] for i in range(2)], u)
        return [q[i] + dt / 6.0 * (k1[i] + 2 * k2[i] + 2 * k3[i] + k4[i]) for i in range(2)]
