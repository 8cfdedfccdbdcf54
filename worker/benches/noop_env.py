"""A no-op exec program for the protocol-overhead benchmark: every episode
answers reward 0 at once. With --raw it speaks the protocol by hand (json
and sys only), without it through curio_env, the Python SDK."""

import json
import os
import sys

HELLO = {"type": "hello", "protocol": 1, "task": "noop",
         "context_box": {"low": [-1.0, -1.0], "high": [1.0, 1.0]}, "action_dim": 3}

if "--raw" in sys.argv:
    out = sys.stdout
    out.write(json.dumps(HELLO) + "\n")
    out.flush()
    for line in sys.stdin:
        msg = json.loads(line)
        if msg["type"] == "episode":
            out.write('{"type":"result","id":%d,"reward":0.0}\n' % msg["id"])
            out.flush()
        elif msg["type"] == "stop":
            break
else:
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "python"))
    import curio_env

    curio_env.serve(lambda context, action: 0.0, task="noop", context_box=([-1, -1], [1, 1]), action_dim=3)
