"""What the machine can hold: cores, memory, and the memory a phase solve needs.

The checks here run before any solving (docs/runs.md, "Checks before any solving"):

* :func:`check_mesh_fits` refuses a mesh limit ``solver.max_nodes`` (and so
  ``solver.nodes``) whose solve could not fit in the memory available, naming both keys,
  the largest mesh that fits and what the refused one would need;
* :func:`cap_processes` caps a number of worker processes (``--workers``, ``--jobs``) at
  the usable cores and at what the memory holds, and says so.

The memory of a solve is a measured, linear model of its mesh size ``m`` (nodes): the
right-hand sides and their Jacobians at the nodes and midpoints, the sparsity pattern,
two sparse Jacobians and LU factors alive at once in a Newton step.
``benchmarks/bench_memory.py`` measures the peak resident memory of a Newton step at
meshes of 250 to 4000 nodes in fresh processes (``benchmarks/results/memory.json``): the
double support takes 158 MB + 445 kB per node, the single support 154 MB + 420 kB (fits
within 1.3 %); a real error-controlled solve at 804 nodes peaked at 0.96 of the model.
:data:`BYTES_PER_NODE` and :data:`BASE_BYTES` are the double support's, rounded up.
"""

from __future__ import annotations

import os

from .errors import ConfigError

#: bytes of peak resident memory per mesh node: the double support's measured slope
#: (445,231 B/node, benchmarks/results/memory.json) rounded up; the single support's is 420 kB
BYTES_PER_NODE = 450_000
#: resident memory of a solving process apart from its mesh: the interpreter, numpy, scipy,
#: Pinocchio, ProxSuite and the model (the fit's intercept, 158 MB, rounded up)
BASE_BYTES = 160_000_000
#: the share of the available memory that the solves may take (the rest: the parent
#: process, the page cache, what the model does not count)
USABLE_SHARE = 0.8


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity; ``os.cpu_count`` elsewhere)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def total_memory() -> int:
    """Bytes of memory this process can ever have: MemTotal, or the cgroup's limit
    (``memory.max``, v2; ``memory.limit_in_bytes``, v1) where it is lower (a container)."""
    total = None
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemTotal:"):
                    total = int(line.split()[1]) * 1024
    except OSError:  # pragma: no cover - not Linux
        pass
    if total is None:  # pragma: no cover
        total = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    for f in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            with open(f) as fh:
                text = fh.read().strip()
        except OSError:
            continue
        if text.isdigit():
            total = min(total, int(text))
    return total


def available_memory() -> int:
    """Bytes of memory available to new work: ``MemAvailable`` of /proc/meminfo (Linux), else
    the free physical pages."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:  # pragma: no cover - not Linux
        pass
    return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")  # pragma: no cover


def solve_bytes(nodes: int) -> int:
    """Peak resident memory (bytes) of one process solving a phase on a mesh of ``nodes`` nodes."""
    return BASE_BYTES + BYTES_PER_NODE * int(nodes)


def largest_mesh(memory: int, processes: int = 1) -> int:
    """The most nodes a phase's mesh may have when ``processes`` solves share ``memory`` bytes."""
    per = USABLE_SHARE * memory / max(processes, 1) - BASE_BYTES
    return max(0, int(per // BYTES_PER_NODE))


def _size(n: float) -> str:
    return f"{n / 2**30:.1f} GiB" if n >= 2**30 else f"{n / 2**20:.0f} MiB"


def check_mesh_fits(max_nodes: int, nodes: int, processes: int = 1, memory: int | None = None) -> None:
    """Refuse a mesh that cannot fit: the refinement may grow a phase's mesh up to
    ``solver.max_nodes`` nodes (its first mesh has ``solver.nodes`` per piece, two pieces in
    a double support), in each of ``processes`` solves at once.  ``memory`` defaults to
    the machine's (:func:`total_memory`): what is free now changes with what else runs,
    and only caps the processes (:func:`cap_processes`).

    Raises
    ------
    ConfigError
        Naming ``solver.max_nodes`` (and ``solver.nodes`` when it alone is too large), the
        largest mesh that fits, what the refused one would need and the memory available.
    """
    memory = total_memory() if memory is None else memory
    limit = largest_mesh(memory, processes)
    who = f"{processes} solves at once" if processes > 1 else "one solve"
    first = 2 * nodes  # a double support's first mesh: two pieces of solver.nodes
    if max(max_nodes, first) <= limit:
        return
    key, value, m = (("solver.max_nodes", max_nodes, max_nodes) if max_nodes >= first
                     else ("solver.nodes", nodes, first))
    raise ConfigError(
        key, value,
        f"a phase's mesh may grow to {m} nodes (solver.max_nodes = {max_nodes}, solver.nodes = {nodes} per "
        f"piece), which would need about {_size(solve_bytes(m))} per solve; with {who} in the "
        f"{_size(memory)} of the machine, the largest mesh that fits is {limit} nodes "
        f"(about {BYTES_PER_NODE // 1000} kB per node, docs/runs.md)",
    )


def cap_processes(requested: int, option: str, max_nodes: int, warn, default: bool = False) -> int:
    """``requested`` worker processes, capped at the usable cores and at the memory.

    Each worker solves one phase at a time, single-threaded and CPU-bound: more of them
    than cores only share the cores (no solve ends sooner; measured in issue 31: 64
    workers on 2 cores finished no point in 10 minutes) while each holds its own memory
    (:func:`solve_bytes` at ``max_nodes``).  ``warn(message)`` is called once when the
    number is capped (``default``: the number is the default, one per core, not the user's).

    Returns
    -------
    int
        The number of processes to start, at least 1.
    """
    cores = usable_cores()
    memory = available_memory()
    by_memory = max(1, int(USABLE_SHARE * memory // solve_bytes(max_nodes)))
    n = max(1, min(requested, cores, by_memory))
    if n < requested:
        why = (f"{cores} usable cores" if n == cores else
               f"{_size(memory)} of memory available, about {_size(solve_bytes(max_nodes))} per worker "
               f"at solver.max_nodes = {max_nodes}")
        asked = f"the default {option} = {requested} (one per core)" if default else f"{option} = {requested}"
        warn(f"{asked} is more than the machine holds ({why}): using {n} "
             f"(each worker solves single-threaded; more than the cores would only share them)")
    return n
