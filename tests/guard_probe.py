"""A stand-in for ``prefect.engine`` under ``python -m castex_flows.guard`` (tests/test_flow_guard.py).

Prints its PID, waits inside castex.interrupt's handlers until a signal asks it to stop, then keeps
waiting a second (a duplicate signal would raise KeyboardInterrupt there), writes what it saw to
``$GUARD_PROBE_OUT`` as JSON and exits 3.
"""

import json
import os
import sys
import time

from castex import interrupt

with interrupt.handling_signals(grace_s=30):
    print(f"probe pid {os.getpid()}", flush=True)
    second = False
    deadline = time.time() + 60
    while not interrupt.requested() and time.time() < deadline:
        time.sleep(0.05)
    try:
        time.sleep(1.0)
    except KeyboardInterrupt:
        second = True
    seen = {"stop": str(interrupt.interrupted("probe", 1, 1, "none")).splitlines()[0], "second": second,
            "sid": os.getsid(0)}
    print("probe done", flush=True)
    with open(os.environ["GUARD_PROBE_OUT"], "w") as fh:
        json.dump(seen, fh)
sys.exit(3)
