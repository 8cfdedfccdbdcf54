"""A fake robot for the exec process tests (standard library only).

It declares the spec of a built-in task (toy-poly, or table-tennis for its
action bounds), runs each episode for --delay-ms of real time and answers
with a reward computed from the action. Scripted faults fire at the N-th
episode request it has received (counted across restarts in COUNT.n):

    --faults 3:crash,5:hang,7:garbage,9:nan,11:error,13:operator,15:exit

crash: exits with status 1 mid-episode; hang: never answers; garbage: prints
a line that is not JSON; nan: answers reward NaN; error: answers an error;
operator: asks for the operator and waits for the worker's resume; exit:
exits with status 0 mid-episode. --always-crash crashes on every episode.

Every action it gets must lie within its declared bounds: one outside makes
it print "ACTION OUT OF BOUNDS" on stderr and exit with status 7. Every
answered episode is appended to COUNT as "ran TRIAL ITERATION EPISODE".
"""

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "worker", "python"))
import curio_env  # noqa: E402

SPECS = {
    "toy-poly": dict(context_box=([-1.0, -1.0], [1.0, 1.0]), action_dim=3, action_bounds=None,
                     diagnostics=["distance", "difficulty"]),
    "table-tennis": dict(context_box=([-7.0, -0.8], [-5.5, 0.8]), action_dim=3,
                         action_bounds=([-1.65, -0.2, 0.1], [-0.85, 1.0, 0.7]),
                         diagnostics=["min_distance", "hit", "landing_x", "landing_y", "on_table", "hit_time"]),
}


class FakeRobot(curio_env.Env):
    def __init__(self, args):
        spec = dict(SPECS[args.task])
        super().__init__(task=args.task, hardware=args.hardware, episode_ms=args.delay_ms + 50,
                         facts={"robot": "fake-robot", "firmware": "0.1"}, **spec)
        self.args = args
        self.faults = {}
        for item in filter(None, args.faults.split(",")):
            n, kind = item.split(":")
            self.faults[int(n)] = kind

    def received(self):
        path = self.args.count + ".n"
        n = int(open(path).read()) if os.path.exists(path) else 0
        n += 1
        with open(path, "w") as f:
            f.write(str(n))
        return n

    def _answer(self, msg):
        n = self.received()
        action = msg["action"]
        if self.action_bounds is not None:
            low, high = self.action_bounds
            for a, lo, hi in zip(action, low, high):
                if not (lo <= a <= hi):
                    sys.stderr.write("fake robot: ACTION OUT OF BOUNDS %r\n" % (action,))
                    sys.stderr.flush()
                    os._exit(7)
        time.sleep(self.args.delay_ms / 1000.0)
        kind = "crash" if self.args.always_crash else self.faults.get(n)
        key = "%d %d %d" % (msg["trial"], msg["iteration"], msg["episode"])
        if kind:
            sys.stderr.write("fake robot: request %d (%s): %s on purpose\n" % (n, key, kind))
            sys.stderr.flush()
        if kind == "crash":
            os._exit(1)
        if kind == "exit":
            sys.exit(0)
        if kind == "hang":
            while True:
                time.sleep(60)
        if kind == "garbage":
            self._out.write("this is not json\n")
            self._out.flush()
            time.sleep(60)
        if kind == "operator":
            self.needs_operator("reset the ball")
        if kind == "error":
            return {"type": "error", "id": msg["id"], "reason": "the gripper slipped"}
        reward = -sum(a * a for a in action)
        if kind == "nan":
            reward = float("nan")
        with open(self.args.count, "a") as f:
            f.write("ran %s\n" % key)
        diag = [0.0] * len(self.diagnostics)
        return {"type": "result", "id": msg["id"], "reward": reward, "diagnostics": diag}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--task", default="toy-poly", choices=sorted(SPECS))
    p.add_argument("--count", required=True)
    p.add_argument("--delay-ms", type=int, default=0)
    p.add_argument("--faults", default="")
    p.add_argument("--always-crash", action="store_true")
    p.add_argument("--hardware", action="store_true")
    args = p.parse_args()
    sys.stderr.write("fake robot: ready\n")
    sys.stderr.flush()
    return FakeRobot(args).serve()


if __name__ == "__main__":
    sys.exit(main())
