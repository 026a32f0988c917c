"""Named fault-injection points for the fault tests (SIGKILL, ENOSPC), inert unless the test sets the env var.

``LYFTPREP_FAULT=<action>:<point>[:<n>]``, points being dotted names such as ``static.mid-write``: the n-th time
(default the first) a process reaches the point, ``kill`` sends SIGKILL to the whole build (its process group,
Dask workers included), ``killworker`` sends SIGKILL to this process only (a Dask worker dying mid-task) once
per build — it leaves the file ``LYFTPREP_FAULT_MARKER`` behind so the restarted worker does not die again —
``enospc`` raises ``OSError(ENOSPC)`` as a full disk would, and ``pause`` stops there: the process connects to
the test's loopback address ``LYFTPREP_FAULT_SIGNAL`` (``host:port``), says where it stopped, and waits until the
test answers (or kills the build). A pause lets a test kill a build at a stage it knows, or hold one build in
the middle while it starts another, with no guess at how long anything takes.
"""

from __future__ import annotations

import errno
import os
import signal
import socket
from collections import Counter

_seen: Counter[str] = Counter()


def fault_point(point: str) -> None:
    spec = os.environ.get("LYFTPREP_FAULT")
    if not spec:
        return
    parts = spec.split(":")
    if len(parts) < 2 or parts[1] != point:
        return
    _seen[point] += 1
    nth = int(parts[2]) if len(parts) > 2 else 1
    if _seen[point] != nth:
        return
    if parts[0] == "killworker":
        marker = os.environ.get("LYFTPREP_FAULT_MARKER", "")
        if marker and not os.path.exists(marker):
            with open(marker, "w") as fh:
                fh.write(str(os.getpid()))
            os.kill(os.getpid(), signal.SIGKILL)
        return
    if parts[0] == "kill":
        try:
            os.killpg(os.getpgid(0), signal.SIGKILL)
        finally:
            os.kill(os.getpid(), signal.SIGKILL)
    if parts[0] == "pause":
        _pause(point, nth)
    if parts[0] == "enospc":
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), f"<fault point {point}>")


def _pause(point: str, nth: int) -> None:
    address = os.environ.get("LYFTPREP_FAULT_SIGNAL", "")
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        raise RuntimeError(f"LYFTPREP_FAULT=pause:{point} needs LYFTPREP_FAULT_SIGNAL=host:port, got {address!r}")
    with socket.create_connection((host, int(port))) as conn:
        conn.sendall(f"paused {point}:{nth} pid {os.getpid()} sid {os.getsid(0)}\n".encode())
        conn.recv(1)  # the test's answer (or its closing the connection) lets the build go on
