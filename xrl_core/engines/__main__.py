"""``python -m xrl_core.engines CMD_FD REPLY_FD``: the tree engine's walker process (:mod:`.walker`)."""

import os
import sys

from xrl_core.engines.walker import serve

if __name__ == "__main__":  # pragma: no cover - the walker process
    try:
        serve(int(sys.argv[1]), int(sys.argv[2]))
    except KeyboardInterrupt:  # Ctrl-C reaches the whole process group; the engine's process reports it
        pass
    else:
        # At once: the engine waits for this exit, and tearing down the interpreter (every env, every
        # module) took 30-60 ms of a 2.5 s run. Nothing is left to flush: replies are written whole.
        sys.stderr.flush()
        os._exit(0)
