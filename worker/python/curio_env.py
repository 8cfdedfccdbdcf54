"""curio_env: run a curio worker's episodes in Python.

Copy this one file next to your code (standard library only, Python 3.8+).
Subclass Env, or wrap a function, and call serve(); then start a worker with

    curio-worker --shm --run RUN_ID --env-exec python3 my_env.py

The worker starts the program, reads its hello, sends it episodes (a
context and the action the worker drew for it) and reads back rewards.
worker/PROTOCOL.md describes the lines exchanged; this module speaks them.

    import curio_env

    class Toy(curio_env.Env):
        task = "toy-poly"
        context_box = ([-1.0, -1.0], [1.0, 1.0])
        action_dim = 3
        diagnostics = ["distance", "difficulty"]

        def episode(self, context, action):
            ...
            return reward, [distance, difficulty]

    if __name__ == "__main__":
        Toy().serve()

or, for a function:

    @curio_env.task(task="toy-poly", context_box=([-1, -1], [1, 1]), action_dim=3)
    def episode(context, action):
        return -sum(a * a for a in action)

    if __name__ == "__main__":
        episode.serve()

episode(context, action) returns the reward, or (reward, diagnostics) with
the diagnostics as a list in the declared order or a dict by name. An
exception fails that episode (the worker reports it with the message) and
the program goes on. Floats cross the pipe exactly: json writes them with
repr, the shortest text that reads back to the same bits.

While the program serves, sys.stdout is the protocol's: print() goes to
stderr (which the worker forwards to its log), so stray prints cannot break
a line.
"""

import json
import sys

PROTOCOL = 1

__all__ = ["Env", "task", "serve", "PROTOCOL"]


class Stop(Exception):
    """Raised inside needs_operator() when the worker says stop."""


def _box(value, name):
    if value is None:
        return None
    if isinstance(value, dict):
        low, high = value["low"], value["high"]
    else:
        low, high = value
    low = [float(x) for x in low]
    high = [float(x) for x in high]
    if len(low) != len(high) or not low:
        raise ValueError("%s: low and high need the same, non-zero length" % name)
    return {"low": low, "high": high}


class Env:
    """An environment served over the exec protocol.

    Set the class attributes (or pass them to __init__) and implement
    episode(). Optional hooks: on_pause(reason), on_resume(), on_stop(reason).
    """

    task = None
    context_box = None  # (low, high)
    action_dim = None
    action_bounds = None  # (low, high) or None
    hardware = False
    episode_ms = 0
    diagnostics = ()
    facts = {}

    def __init__(self, **spec):
        for key, value in spec.items():
            if not hasattr(type(self), key):
                raise TypeError("unknown setting %r" % key)
            setattr(self, key, value)
        self._out = None
        self._in = None
        self._backlog = []

    # -- what a task implements ------------------------------------------------

    def episode(self, context, action):
        """Runs one episode; returns the reward or (reward, diagnostics)."""
        raise NotImplementedError("implement episode(context, action)")

    def on_pause(self, reason):
        """The operator paused the worker: no episode comes until on_resume."""

    def on_resume(self):
        """The pause is over."""

    def on_stop(self, reason):
        """The worker is leaving: bring the hardware to a safe state."""

    # -- helpers ---------------------------------------------------------------

    def needs_operator(self, reason, wait=True):
        """Asks for a person (e.g. "reset the ball"): the worker pauses and
        shows the reason in its log and the run's status.

        With wait=True (the default) this returns once the operator answers
        (SIGUSR2 to the worker, which sends resume). With wait=False it
        returns at once; call operator_done() when the operator is done.
        """
        self._send({"type": "needs_operator", "reason": str(reason)})
        if not wait:
            return
        while True:
            msg = self._read_line()
            if msg is None:
                raise Stop("the worker closed the pipe")
            kind = msg.get("type")
            if kind == "resume":
                self.on_resume()
                return
            if kind == "stop":
                self.on_stop(msg.get("reason", ""))
                raise Stop(msg.get("reason", ""))
            if kind == "pause":
                self.on_pause(msg.get("reason", ""))
            else:
                self._backlog.append(msg)

    def operator_done(self):
        """Says that the operator did what needs_operator() asked."""
        self._send({"type": "operator_done"})

    # -- the protocol ----------------------------------------------------------

    def hello(self):
        """The hello line this program sends first."""
        if not self.task or self.context_box is None or not self.action_dim:
            raise ValueError("set task, context_box and action_dim")
        msg = {
            "type": "hello",
            "protocol": PROTOCOL,
            "task": str(self.task),
            "context_box": _box(self.context_box, "context_box"),
            "action_dim": int(self.action_dim),
            "hardware": bool(self.hardware),
            "episode_ms": int(self.episode_ms),
            "diagnostics": [str(d) for d in self.diagnostics],
        }
        if self.action_bounds is not None:
            msg["action_bounds"] = _box(self.action_bounds, "action_bounds")
        if self.facts:
            msg["facts"] = {str(k): str(v) for k, v in self.facts.items()}
        return msg

    def _send(self, msg):
        self._out.write(json.dumps(msg, separators=(",", ":")) + "\n")
        self._out.flush()

    def _read(self):
        if self._backlog:
            return self._backlog.pop(0)
        return self._read_line()

    def _read_line(self):
        while True:
            line = self._in.readline()
            if not line:
                return None
            line = line.strip()
            if line:
                return json.loads(line)

    def _answer(self, msg):
        ident = msg["id"]
        try:
            got = self.episode(msg["context"], msg["action"])
        except Stop:
            raise
        except Exception as e:  # the episode fails, the program goes on
            return {"type": "error", "id": ident, "reason": "%s: %s" % (type(e).__name__, e)}
        if isinstance(got, tuple):
            reward, diag = got
        else:
            reward, diag = got, []
        if isinstance(diag, dict):
            diag = [diag[name] for name in self.diagnostics]
        try:
            reward = float(reward)
            diag = [float(d) for d in diag]
        except (TypeError, ValueError) as e:
            return {"type": "error", "id": ident, "reason": "episode() returned a non-number: %s" % e}
        if len(diag) != len(self.diagnostics):
            return {
                "type": "error",
                "id": ident,
                "reason": "episode() returned %d diagnostics, %d are declared" % (len(diag), len(self.diagnostics)),
            }
        return {"type": "result", "id": ident, "reward": reward, "diagnostics": diag}

    def serve(self, stdin=None, stdout=None):
        """Says hello and answers episodes until the worker says stop or
        closes stdin; returns the exit code (0)."""
        self._in = stdin or sys.stdin
        self._out = stdout or sys.stdout
        if stdout is None:
            sys.stdout = sys.stderr  # print() must not break the protocol
        self._send(self.hello())
        try:
            while True:
                msg = self._read()
                if msg is None:
                    return 0
                kind = msg.get("type")
                if kind == "episode":
                    self._send(self._answer(msg))
                elif kind == "pause":
                    self.on_pause(msg.get("reason", ""))
                elif kind == "resume":
                    self.on_resume()
                elif kind == "stop":
                    self.on_stop(msg.get("reason", ""))
                    return 0
        except Stop:
            return 0
        except (BrokenPipeError, KeyboardInterrupt):
            return 0


class _FunctionEnv(Env):
    def __init__(self, fn, **spec):
        super().__init__(**spec)
        self._fn = fn

    def episode(self, context, action):
        return self._fn(context, action)

    def __call__(self, context, action):
        return self._fn(context, action)


def task(**spec):
    """Decorator: turns episode(context, action) into an Env with the given
    settings (task, context_box, action_dim, ...); call .serve() on it."""

    def wrap(fn):
        return _FunctionEnv(fn, **spec)

    return wrap


def serve(fn, **spec):
    """Serves episode function fn with the given settings; exits the process."""
    sys.exit(_FunctionEnv(fn, **spec).serve())
