"""Shared helpers of the tests."""

import os
import signal
import time

import numpy as np
import pytest

from bip_opt.constraints import Closure
from bip_opt.dynamics import HamiltonianDynamics


def write_urdf(tmp_path, text, name="robot.urdf"):
    """``text`` written to ``tmp_path / name``; its path."""
    path = tmp_path / name
    path.write_text(text)
    return path


def make_dynamics(bip, kind, nh=3, heel_x=0.21):
    closure = Closure(bip, heel_x, nh) if kind == "dsp" else None
    return HamiltonianDynamics(bip, kind, closure)


def standing_theta(bip):
    """Feet together and flat, legs straight, trunk upright (paper angles, rad)."""
    half_pi = np.pi / 2
    return np.array(
        [bip.theta1_flat, half_pi, half_pi, -half_pi, -half_pi, bip.theta6_flat, half_pi]
    )


# --- processes (Linux /proc) -----------------------------------------------------------
def sigint_as_in_a_terminal():
    """``preexec_fn`` of a child process a test interrupts: SIGINT at its default disposition,
    so that Python installs its KeyboardInterrupt handler as in a terminal.  A background job
    of a non-interactive shell inherits SIGINT ignored (POSIX), and so would the child of a
    test run started that way: it would ignore the test's Ctrl-C."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)



def children(pid: int) -> list[tuple[int, str]]:
    """(pid, start time) of the child processes of ``pid`` (Linux /proc)."""
    out = []
    for task in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{task}/children") as fh:
            out += [int(c) for c in fh.read().split()]
    return [(c, start_time(c)) for c in out]


def start_time(pid: int):
    try:
        with open(f"/proc/{pid}/stat") as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
    except FileNotFoundError:
        return None
    return None if fields[0] == "Z" else fields[19]  # state, starttime (field 22)


def still_running(procs) -> list[int]:
    """Those of ``procs`` that still run (same pid and start time, not a zombie)."""
    return [pid for pid, start in procs if start_time(pid) == start]


def descendants(pid: int) -> list[tuple[int, str]]:
    """(pid, start time) of every living process below ``pid``, children first."""
    out = []
    try:
        kids = children(pid)
    except FileNotFoundError:
        return out
    for c, start in kids:
        if start is not None:
            out.append((c, start))
            out += descendants(c)
    return out


def wait_for(predicate, timeout: float, what: str, proc=None):
    """The first true value of ``predicate()``, polled every 0.05 s for ``timeout`` s; the
    test fails on the timeout, or as soon as ``proc`` (a Popen) has ended."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        value = predicate()
        if value:
            return value
        if proc is not None and proc.poll() is not None:
            pytest.fail(f"the command ended before {what}: {proc.communicate()[1][-2000:]}")
        time.sleep(0.05)
    pytest.fail(f"timed out after {timeout} s waiting for {what}")
