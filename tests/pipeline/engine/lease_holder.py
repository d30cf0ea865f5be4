"""A real process holding a lease, for the lease tests (tests/pipeline/engine/test_lease.py,
tests/faults/test_concurrent_runs.py):

    python -m tests.pipeline.engine.lease_holder URI WHAT

Takes the lease (exit 2 with the refusal on stderr if another holds it), prints one JSON line
``{"token": ..., "pid": ...}`` on stdout once it holds it, then checks it every 50 ms until a line arrives on
stdin (then releases it and exits 0) or the check fails (``lost: ...`` on stderr, exit 3).
"""

from __future__ import annotations

import json
import os
import select
import sys

from pipeline.engine import lease
from pipeline.errors import LeaseHeld, LeaseLost


def main(uri: str, what: str) -> int:
    try:
        with lease.hold(uri, what) as held:
            print(json.dumps({"token": held.token, "pid": os.getpid()}), flush=True)
            while True:
                ready, _, _ = select.select([sys.stdin], [], [], 0.05)
                if ready:
                    sys.stdin.readline()
                    return 0
                held.check()
    except LeaseHeld as exc:
        print(f"refused: {exc}", file=sys.stderr, flush=True)
        return 2
    except LeaseLost as exc:
        print(f"lost: {exc}", file=sys.stderr, flush=True)
        return 3


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], sys.argv[2]))
