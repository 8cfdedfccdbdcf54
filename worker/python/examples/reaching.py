"""reaching in Python: a port of curio's built-in 5-link `reaching` task.

    curio-worker --shm --run RUN_ID --env-exec python3 worker/python/examples/reaching.py

A planar arm of five unit links, base at the origin, reaches for the goal
(x, y) in [0, 3] x [-3, 3] (the context). One DMP per joint (alpha = 25,
beta = 6.25, alpha_z = 3, tau = 1, dt = 0.01, 100 steps, 5 basis
functions, goal = start = 0); the action is the 25 forcing weights, joint
by joint. Reward: -1e-3 |a|^2 - |ee - goal|^2 at the last step.

The rewards match the built-in task's to about 1e-12: the same formulas in
the same order, but exp, sin and cos come from Python's C library, not
from the Rust libm crate, so the last bits may differ.
"""

import math
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import curio_env  # noqa: E402

ALPHA, BETA, ALPHA_Z, TAU, DT, STEPS, N_BASIS = 25.0, 6.25, 3.0, 1.0, 0.01, 100, 5
LINKS = 5
ACTION_PENALTY = 1e-3


def forcing_basis():
    """The DMP's tabulated basis, tau^2 alpha beta psi_j(z_n) / sum_k psi_k(z_n)."""
    decay = math.exp(-TAU * ALPHA_Z * DT)
    phase, z = [], 1.0
    for _ in range(STEPS + 1):
        phase.append(z)
        z *= decay
    span = (STEPS - 1) * DT
    centres = [math.exp(-TAU * ALPHA_Z * (span * j / (N_BASIS - 1))) for j in range(N_BASIS)]
    widths = []
    for j in range(N_BASIS):
        gap = centres[j + 1] - centres[j] if j + 1 < N_BASIS else centres[j] - centres[j - 1]
        widths.append(1.0 / (gap * gap))
    spring = TAU * TAU * ALPHA * BETA
    rows = []
    for z in phase[:STEPS]:
        row = []
        for cj, hj in zip(centres, widths):
            d = z - cj
            row.append(math.exp(-hj * d * d))
        total = 0.0
        for p in row:
            total += p
        rows.append([spring * (p / total) for p in row])
    return rows, spring, TAU * ALPHA


class Reaching(curio_env.Env):
    task = "reaching"
    context_box = ([0.0, -3.0], [3.0, 3.0])
    action_dim = LINKS * N_BASIS
    diagnostics = ["ee_x", "ee_y", "distance"]

    def __init__(self, **spec):
        super().__init__(**spec)
        self.rows, self.spring, self.damping = forcing_basis()

    def final_angles(self, action):
        angles = []
        for k in range(LINKS):
            w = action[N_BASIS * k : N_BASIS * (k + 1)]
            y, v = 0.0, 0.0
            for row in self.rows:
                f = 0.0
                for b, wj in zip(row, w):
                    f += b * wj
                acc = self.spring * (0.0 - y) - self.damping * v + f
                v += DT * acc
                y += DT * v
            angles.append(y)
        return angles

    def episode(self, context, action):
        gx, gy = context
        x = y = theta = 0.0
        for q in self.final_angles(action):
            theta += q
            x += math.cos(theta)
            y += math.sin(theta)
        dx, dy = x - gx, y - gy
        dist_sq = dx * dx + dy * dy
        penalty = 0.0
        for a in action:
            penalty += a * a
        return -ACTION_PENALTY * penalty - dist_sq, [x, y, math.sqrt(dist_sq)]


if __name__ == "__main__":
    sys.exit(Reaching().serve())
