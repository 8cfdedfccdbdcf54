"""A planar 5-link arm in MuJoCo reaching for goals (mujoco from PyPI).

    python3 -m pip install mujoco
    curio-worker --shm --run RUN_ID --env-exec python3 worker/python/examples/mujoco_arm.py

Five hinge joints about z, unit links, no contacts, gravity along -z (so it
does not act on the plane of motion), position servos on every joint. The
action is the 25 DMP forcing weights of the `reaching` task (five per joint,
the same DMP constants): the DMPs give each joint's target trajectory over
100 steps of 10 ms, the servos track it through MuJoCo's rigid-body
dynamics (inertia, damping, servo lag), and the reward is reaching's:
-1e-3 |a|^2 - |ee - goal|^2 with the end effector where physics left it.

The task spec is reaching's (goal (x, y) in [0, 3] x [-3, 3], 25 actions,
diagnostics ee_x, ee_y, distance); its id is `mujoco-reaching`, or what
--task-id says (e.g. `--task-id reaching` to run a `reaching` experiment
on this simulator). hardware: false; MuJoCo is deterministic on one
machine, so a seeded run repeats itself there.
"""

import argparse
import math
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
sys.path.insert(0, HERE)
import curio_env  # noqa: E402
from reaching import ACTION_PENALTY, DT, LINKS, N_BASIS, forcing_basis  # noqa: E402

try:
    import mujoco
except ImportError:
    sys.stderr.write("mujoco_arm.py needs MuJoCo: python3 -m pip install mujoco\n")
    sys.exit(2)

SUBSTEPS = 5  # physics steps of 2 ms per 10 ms control step


def model_xml():
    bodies, close = [], []
    for k in range(LINKS):
        pos = "0 0 0" if k == 0 else "1 0 0"
        bodies.append(
            '<body name="link%d" pos="%s">'
            '<joint name="j%d" type="hinge" axis="0 0 1" damping="0.5"/>'
            '<geom type="capsule" fromto="0 0 0 1 0 0" size="0.04" mass="0.5"/>' % (k, pos, k)
        )
        close.append("</body>")
    site = '<site name="ee" pos="1 0 0" size="0.01"/>'
    actuators = "".join(
        '<position joint="j%d" kp="60" kv="4"/>' % k for k in range(LINKS)
    )
    return (
        '<mujoco model="planar-arm">'
        '<option timestep="%g" gravity="0 0 -9.81" integrator="implicitfast"/>'
        '<default><geom contype="0" conaffinity="0"/></default>'
        "<worldbody>%s%s%s</worldbody>"
        "<actuator>%s</actuator>"
        "</mujoco>" % (DT / SUBSTEPS, "".join(bodies), site, "".join(close), actuators)
    )


class MujocoArm(curio_env.Env):
    task = "mujoco-reaching"
    context_box = ([0.0, -3.0], [3.0, 3.0])
    action_dim = LINKS * N_BASIS
    diagnostics = ["ee_x", "ee_y", "distance"]
    facts = {"simulator": "mujoco " + mujoco.__version__}

    def __init__(self, **spec):
        super().__init__(**spec)
        self.model = mujoco.MjModel.from_xml_string(model_xml())
        self.data = mujoco.MjData(self.model)
        self.ee = self.model.site("ee").id
        self.rows, self.spring, self.damping = forcing_basis()

    def targets(self, action):
        """Each joint's DMP trajectory, one row of LINKS targets per step."""
        ys = [0.0] * LINKS
        vs = [0.0] * LINKS
        out = []
        for row in self.rows:
            for k in range(LINKS):
                w = action[N_BASIS * k : N_BASIS * (k + 1)]
                f = 0.0
                for b, wj in zip(row, w):
                    f += b * wj
                acc = self.spring * (0.0 - ys[k]) - self.damping * vs[k] + f
                vs[k] += DT * acc
                ys[k] += DT * vs[k]
            out.append(list(ys))
        return out

    def episode(self, context, action):
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        for target in self.targets(action):
            d.ctrl[:] = target
            mujoco.mj_step(m, d, nstep=SUBSTEPS)
        mujoco.mj_forward(m, d)
        x, y = float(d.site_xpos[self.ee][0]), float(d.site_xpos[self.ee][1])
        dx, dy = x - context[0], y - context[1]
        dist_sq = dx * dx + dy * dy
        penalty = 0.0
        for a in action:
            penalty += a * a
        return -ACTION_PENALTY * penalty - dist_sq, [x, y, math.sqrt(dist_sq)]


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task-id", default=MujocoArm.task, help="the task id the hello says")
    args = p.parse_args()
    return MujocoArm(task=args.task_id).serve()


if __name__ == "__main__":
    sys.exit(main())
