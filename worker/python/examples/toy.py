"""toy-poly in Python: a port of curio's built-in `toy-poly` task.

    curio-worker --shm --run RUN_ID --env-exec python3 worker/python/examples/toy.py

Context s in [-1, 1]^2, action a in R^3,

    u     = (s1 + s2) / 2
    a*(s) = (s1 (3 - s1^2) / 2,  1 - 2 s2^2,  u (3 - u^2) / 4)
    c(s)  = 1/2 + 9/2 ((1 + s1) / 2)^2
    r     = -c(s) |a - a*(s)|^2

Why toy-poly and not toy: the built-in `toy` uses sin and cos, which curio
computes with the Rust libm crate and Python with the platform's C library;
the two may differ in the last bit. toy-poly uses + - * / and sqrt only,
which IEEE 754 rounds correctly everywhere, so this port gives the built-in
task's bits and a run through it gives the built-in run's policy digest.
The operations below are written in the built-in's order (the sum as an
explicit loop: Python 3.12's sum() of floats rounds differently).
"""

import math
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import curio_env  # noqa: E402


class ToyPoly(curio_env.Env):
    task = "toy-poly"
    context_box = ([-1.0, -1.0], [1.0, 1.0])
    action_dim = 3
    diagnostics = ["distance", "difficulty"]

    def episode(self, context, action):
        s1, s2 = context
        u = 0.5 * (s1 + s2)
        best = (s1 * (3.0 - s1 * s1) / 2.0, 1.0 - 2.0 * s2 * s2, u * (3.0 - u * u) / 4.0)
        sq = 0.0
        for b, a in zip(best, action):
            sq += (a - b) * (a - b)
        w = 0.5 * (1.0 + s1)
        c = 0.5 + 4.5 * w * w
        return -c * sq, [math.sqrt(sq), c]


if __name__ == "__main__":
    sys.exit(ToyPoly().serve())
