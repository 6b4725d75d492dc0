"""Result files: ``DIR/<phase>.npz`` per phase and ``DIR/summary.json``.

Every file is written atomically (temporary file in the same folder, then
``os.replace``) with the mode the umask gives a new file (0644 under the usual 022).
A whole results directory is written all-or-nothing by :class:`StagedDirectory`:
into a hidden staging directory beside it, swapped in at the end, under a lock that
refuses a second run into the same directory (docs/runs.md).  Every file of a run
carries its run id (``summary.json`` and each phase file), which the readers check.

Phase file arrays (N time samples)
----------------------------------
=================  ===========  =====================================================
name               shape        meaning
=================  ===========  =====================================================
t                  (N,)         time (s), absolute within the sequence
theta              (N, 7)       paper angles theta_1..theta_7 (rad)
theta_dot          (N, 7)       their rates (rad/s)
q, qdot, p         (N, nq)      phase configuration, rates, momenta (nq = 6 or 7)
w                  (N, 2 nq)    costates (w_q, w_p)
tau                (N, 6)       URDF joint torques (N m), chain order j2 j3 j7 j4 j5 j6
tau_paper          (N, 6)       the paper's T21 T32 T73 T74 T45 T56 (N m)
joint_rates        (N, 6)       relative rates across the six actuated joints (rad/s)
lam                (N, 3)       front-foot multipliers (N, N, N m); zeros in SSP
contact_rear       (N, 3)       rear/stance foot (T, N_A, N_B) (N); N_A = 0 in DSP
contact_front      (N, 3)       front foot (T_AB6, N_A6, N_B6) (N); zeros in SSP
tau_mid            (N, 6)       Hermite-Simpson: tau at the midpoint of [t_j, t_j+1] (N m);
                                NaN in the last row and for zero-length intervals (optional)
contact_rear_mid   (N, 3)       likewise contact_rear (N) (optional)
contact_front_mid  (N, 3)       likewise contact_front (N) (optional)
origin_x           ()           X of this phase's frame origin in the sequence (m)
origin_y           ()           its height above the sequence's first ground (m; a stair's;
                                0 when absent)
kind               ()           "ssp" or "dsp"
name               ()           phase name
switch_time        ()           heel-rocker end t^t + eps (s); NaN in SSP
run_id             ()           the run that wrote the file, as in summary.json
=================  ===========  =====================================================
"""

from __future__ import annotations

import contextlib
import datetime
import fcntl
import json
import os
import shutil
import signal
import stat
import tempfile
import threading
import uuid
import zipfile
from pathlib import Path

import numpy as np

from .errors import ArgumentError, BipOptError

PHASE_ARRAYS = (
    "t", "theta", "theta_dot", "q", "qdot", "p", "w", "tau", "tau_paper", "joint_rates",
    "lam", "contact_rear", "contact_front",
)  # fmt: skip
#: written by the Hermite–Simpson scheme only (its controls at the interval midpoints), and
#: the maximized Hamiltonian at the nodes (J/s; files of earlier versions lack it)
OPTIONAL_PHASE_ARRAYS = ("tau_mid", "contact_rear_mid", "contact_front_mid", "hamiltonian")


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _current_umask()
#: Mode of every file and directory written: what ``open`` and ``mkdir`` give under the umask.
FILE_MODE = 0o666 & ~_UMASK
DIR_MODE = 0o777 & ~_UMASK


def new_run_id() -> str:
    """A run id: UTC start time and a random uuid4, e.g. ``20261212T101500Z-3f2a...``."""
    now = datetime.datetime.now(datetime.timezone.utc)
    return f"{now:%Y%m%dT%H%M%SZ}-{uuid.uuid4().hex}"


def publish(tmp, path) -> Path:
    """Give a mkstemp file (mode 0600) the usual mode, then move it onto ``path``."""
    os.chmod(tmp, FILE_MODE)
    os.replace(tmp, path)
    return Path(path)


def _kind(mode: int) -> str:
    """What a file of this ``st_mode`` is, in words."""
    for test, name in ((stat.S_ISREG, "a regular file"), (stat.S_ISDIR, "a directory"),
                       (stat.S_ISFIFO, "a FIFO (named pipe)"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return "not a regular file"


def replaceable_file(path, what: str = "") -> Path:
    """The path a file may be written at: ``path`` with its symbolic links resolved (a link
    stays a link; the file it points to is replaced), which either does not exist yet or
    is a regular file.

    Raises
    ------
    BipOptError
        ``path`` is a directory, a device, a FIFO, a socket (bip-opt replaces only regular
        files: renaming over a device would turn it into a file), or cannot be looked at
        (a symbolic link loop, no permission).  The message names ``what`` and the path.
    """
    name = f"{what} {path}".strip()
    real = Path(os.path.realpath(path))
    try:
        st = os.stat(real)
    except (FileNotFoundError, NotADirectoryError):  # a path through a file: make_dirs names the file
        return real
    except OSError as exc:  # ELOOP, EACCES
        raise BipOptError(f"cannot write {name}: {_reason(exc)}") from None
    if not stat.S_ISREG(st.st_mode):
        raise BipOptError(f"cannot write {name}: it exists and is {_kind(st.st_mode)}; "
                          f"bip-opt replaces only regular files")
    return real


def atomic_write(path, write, durable: bool = False) -> Path:
    """Write ``path`` through ``write(binary file)`` atomically, with :data:`FILE_MODE`.

    A process killed at any moment leaves either the previous file or the new one.
    With ``durable``, the data and the rename are also flushed to the disk (fsync of the
    file, then of its folder), so that a power cut leaves one of the two as well.  Only a
    regular file (or a path that does not exist) is replaced, through its symbolic links
    (:func:`replaceable_file`); parent folders made for it are removed again if the
    write fails or is interrupted.
    """
    path = replaceable_file(path)
    created = make_dirs(path.parent, str(path))
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except BaseException:
        remove_dirs(created)
        raise
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            if durable:
                fh.flush()
                os.fsync(fh.fileno())
        replaceable_file(path)  # still a regular file or nothing: checked again just before the rename
        publish(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        remove_dirs(created)
        raise
    if durable:
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
    return path


def write_phase(path, *, name: str, kind: str, origin_x: float = 0.0, switch_time: float = np.nan,
                run_id: str | None = None, origin_y: float = 0.0, **arrays) -> Path:
    """Write one phase file atomically; every array of :data:`PHASE_ARRAYS` is required."""
    missing = [k for k in PHASE_ARRAYS if k not in arrays]
    if missing:
        raise ArgumentError(f"phase {name!r}: missing arrays {missing}")
    extra = sorted(set(arrays) - set(PHASE_ARRAYS) - set(OPTIONAL_PHASE_ARRAYS))
    if extra:
        raise ArgumentError(f"phase {name!r}: unknown arrays {extra}")
    data = {k: np.asarray(v, dtype=float) for k, v in arrays.items()}
    N = data["t"].shape[0]
    for k, v in data.items():
        if v.shape[0] != N:
            raise ArgumentError(f"phase {name!r}: array {k!r} has {v.shape[0]} rows, t has {N}")
    data.update(name=np.array(name), kind=np.array(kind), origin_x=np.array(float(origin_x)),
                switch_time=np.array(float(switch_time)))
    if origin_y:  # a stair's phase; level phases' files are as before
        data["origin_y"] = np.array(float(origin_y))
    if run_id is not None:
        data["run_id"] = np.array(run_id)
    atomic_write(path, lambda fh: np.savez(fh, **data))
    return Path(path)


def read_phase(path) -> dict:
    """A phase file as a dict of arrays (``name``, ``kind``, ``run_id`` as str, scalars as float).

    Raises
    ------
    BipOptError
        The file cannot be read or is not a phase file (the message names it).
    """
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            if fh.read(4) != b"PK\x03\x04":
                raise BipOptError(f"cannot read phase file {path}: not a .npz (zip) file")
        with np.load(path, allow_pickle=False) as z:
            out = {k: z[k] for k in z.files}
    except BipOptError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        # truncated or foreign files; allow_pickle=False refuses object arrays
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else exc
        raise BipOptError(f"cannot read phase file {path}: {reason}") from None
    missing = [k for k in ("name", "kind", "origin_x", "switch_time") if k not in out]
    if missing:
        raise BipOptError(f"cannot read phase file {path}: not a bip-opt phase file (no {', '.join(missing)})")
    for k in ("name", "kind", "run_id"):
        if k in out:
            out[k] = str(out[k])
    for k in ("origin_x", "switch_time"):
        out[k] = float(out[k])
    out["origin_y"] = float(out.get("origin_y", 0.0))
    return out


def write_summary(path, summary: dict) -> Path:
    """summary.json, atomically, with NaN/inf written as null."""

    def clean(v):
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        if isinstance(v, np.ndarray):
            return clean(v.tolist())
        if isinstance(v, (np.floating, float)):
            return float(v) if np.isfinite(v) else None
        if isinstance(v, np.integer):
            return int(v)
        if isinstance(v, np.bool_):
            return bool(v)
        return v

    text = json.dumps(clean(summary), indent=2) + "\n"
    atomic_write(path, lambda fh: fh.write(text.encode()))
    return Path(path)


def read_results(directory) -> tuple[dict, list[dict]]:
    """(summary, phases in sequence order) of a results directory.

    Raises
    ------
    BipOptError
        Missing directory, summary.json or phase file; an unreadable file; a phase
        file whose run id is not the summary's (a file of another run).
    """
    d = Path(directory)
    if not d.is_dir():
        raise BipOptError(f"results directory not found: {d}")
    sp = d / "summary.json"
    if not sp.exists():
        raise BipOptError(f"not a results directory (no summary.json): {d}")
    try:
        summary = json.loads(sp.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else exc
        raise BipOptError(f"cannot read {sp}: {reason}") from None
    if not isinstance(summary, dict):
        raise BipOptError(f"cannot read {sp}: not a JSON object")
    names = summary.get("sequence") or [p["name"] for p in summary.get("phases", [])]
    run_id = summary.get("run_id")
    phases = []
    for n in names:
        f = d / f"{n}.npz"
        if not f.exists():
            raise BipOptError(f"phase file missing: {f}")
        ph = read_phase(f)
        if ph.get("run_id") != run_id:
            raise BipOptError(
                f"phase file {f} belongs to another run (run id {ph.get('run_id')}) than {sp} "
                f"(run id {run_id}): the directory mixes two runs"
            )
        phases.append(ph)
    return summary, phases


# --- paths given by the user -----------------------------------------------------------
def _reason(exc: OSError) -> str:
    return exc.strerror or str(exc)


def make_dirs(path, what: str) -> list[Path]:
    """Create ``path`` and its missing parents; return the directories created, outermost first.

    Raises
    ------
    BipOptError
        "cannot write <what>: <reason>", one line (``what`` names the user's path): an
        ancestor that is a file, no permission, ...
    """
    path = Path(os.path.abspath(path))
    missing = []
    p = path
    while not p.exists() and p != p.parent:
        missing.append(p)
        p = p.parent
    if not p.is_dir():
        raise BipOptError(f"cannot write {what}: {p} is not a directory")
    created = []
    try:
        for q in reversed(missing):
            os.mkdir(q)
            created.append(q)
    except OSError as exc:
        remove_dirs(created)
        raise BipOptError(f"cannot write {what}: {_reason(exc)} ({exc.filename})") from None
    return created


def remove_dirs(created) -> None:
    """Remove directories that :func:`make_dirs` created, if they are still empty."""
    for q in reversed(list(created)):
        with contextlib.suppress(OSError):
            os.rmdir(q)


def check_file_target(path, what: str) -> Path:
    """Check, before any long work, that a file can be written at ``path``.

    The path must be a regular file or not exist (:func:`replaceable_file`; symbolic
    links are followed).  The missing parent directories are made, a temporary file is
    tried there, and the directories made are removed again (the write makes them when it
    comes), so a run that is refused or interrupted later leaves no folder behind.
    Returns the absolute path with its links resolved.

    Raises
    ------
    BipOptError
        One line naming ``what``, the path and the reason.
    """
    real = replaceable_file(os.path.abspath(path), what)
    created = make_dirs(real.parent, f"{what} {path}")
    try:
        fd, tmp = tempfile.mkstemp(dir=real.parent, prefix=f".{real.name}.", suffix=".tmp")
        os.close(fd)
        os.unlink(tmp)
    except OSError as exc:
        raise BipOptError(f"cannot write {what} {path}: {_reason(exc)}") from None
    finally:
        remove_dirs(created)
    return real


#: the largest input text file read (a configuration, a sweep file, a URDF): the full default
#: configuration is 7 kB and the shipped URDF 15 kB, so 4 MiB is far above any real one
MAX_INPUT_BYTES = 4 << 20


def read_input_file(path, key: str, limit: int = MAX_INPUT_BYTES) -> bytes:
    """The bytes of a small input file given by the user (a configuration, a sweep file, a
    URDF); ``key`` is the name of the parameter that gave the path (``config``...).

    Refused before reading: a path that does not exist, a directory, anything that is
    not a regular file (``/dev/zero``, a FIFO: either would be read for ever or block),
    a file larger than ``limit`` bytes.  At most ``limit + 1`` bytes are ever read.

    Raises
    ------
    ParameterError
        Naming ``key``, the path and the reason (the size and the limit).
    """
    from .errors import ParameterError

    p = Path(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise ParameterError(key, str(p), "file not found") from None
    except OSError as exc:
        raise ParameterError(key, str(p), f"cannot read: {_reason(exc)}") from None
    if stat.S_ISDIR(st.st_mode):
        raise ParameterError(key, str(p), "is a directory, expected a file")
    if not stat.S_ISREG(st.st_mode):
        raise ParameterError(key, str(p), f"is {_kind(st.st_mode)}, expected a regular file")
    too_big = f"is larger than {limit} bytes ({limit >> 20} MiB), the most an input file may hold"
    if st.st_size > limit:
        raise ParameterError(key, str(p), f"{too_big} ({st.st_size} bytes)")
    try:
        with open(p, "rb") as fh:
            data = fh.read(limit + 1)
    except OSError as exc:
        raise ParameterError(key, str(p), f"cannot read: {_reason(exc)}") from None
    if len(data) > limit:  # grew since the stat
        raise ParameterError(key, str(p), too_big)
    return data


def warn(message: str) -> None:
    """A warning on stderr, one line (the command goes on)."""
    import sys

    print(f"bip-opt: warning: {message}", file=sys.stderr, flush=True)


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@contextlib.contextmanager
def signals_deferred(reraise: bool = True):
    """Hold SIGINT and SIGTERM back while a few renames or a clean-up run.

    Inside the block both signals are blocked in this thread and their handlers only
    record them, so neither is ever raised as an exception in the block.  The block
    may take one with ``signal.sigtimedwait(STOP_SIGNALS, timeout)`` and consume it.

    Parameters
    ----------
    reraise : bool
        Raise the first signal received again when the block ends, so Ctrl-C still stops
        the program, but never between two renames of :class:`StagedDirectory`.

    Yields
    ------
    list of int
        The signal numbers received by the handlers so far.

    Notes
    -----
    A KeyboardInterrupt raised inside ``subprocess.Popen.wait`` or ``poll`` can leave
    the Popen's private waitpid lock held.  Every later ``wait()`` on that process then
    blocks for ever (seen in CI as a viewer that printed "stopped" and hung).  Code that
    waits for a child until Ctrl-C therefore waits inside this block.  Outside the main
    thread (where handlers cannot be set and signals do not arrive) this does nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield []
        return
    received: list[int] = []
    previous = {s: signal.signal(s, lambda signum, frame: received.append(signum)) for s in STOP_SIGNALS}
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    try:
        yield received
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)  # one still pending lands in received
        for s, handler in previous.items():
            signal.signal(s, handler)
        if reraise and received:
            signal.raise_signal(received[0])


@contextlib.contextmanager
def interrupts_after(what: str = ""):
    """Hold Ctrl-C and SIGTERM back until a call into foreign C code returns, then raise them.

    A KeyboardInterrupt raised inside a callback of a C library (CasADi calling back
    into Python while IPOPT iterates) is caught there: IPOPT reports
    ``NonIpopt_Exception_Thrown`` and the program would go on as if nothing was asked.
    Inside this block the signals that Python handles (SIGINT; SIGTERM where the command
    line turns it into KeyboardInterrupt) are only recorded; when the block ends the
    first is delivered again, to its own handler.  A signal left to the kernel (a
    worker's SIGTERM, which kills it at once; an ignored SIGINT) is not touched, so a
    worker still stops at once.  Outside the main thread this does nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received: list[int] = []
    previous = {}
    for sig in STOP_SIGNALS:
        handler = signal.getsignal(sig)
        if callable(handler):
            previous[sig] = signal.signal(sig, lambda signum, frame: received.append(signum))
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if received:
            signal.raise_signal(received[0])


# --- whole directories, all-or-nothing -------------------------------------------------
#: the file list of a directory that bip-opt wrote, in that directory (docs/runs.md)
MANIFEST = ".bip-opt-files.json"
MANIFEST_FORMAT = "bip-opt-files/1"
#: how many foreign entries an error message lists
LISTED = 5


def write_manifest(directory, what: str, run_id: str) -> Path:
    """Write ``directory/.bip-opt-files.json``: what the directory is, the run id and every
    file and folder in it (relative paths, sorted), the manifest itself excepted.

    A directory is bip-opt's to replace only while it holds nothing but what this list
    names (:func:`foreign_entries`).  A sub-folder with a manifest of its own (the plots
    that ``bip-opt plot`` redraws inside a results directory) answers for itself.
    """
    d = Path(directory)
    files, dirs = [], []
    for root, subdirs, names in os.walk(d):
        rel = Path(root).relative_to(d)
        dirs += [str(rel / n) for n in subdirs]
        files += [str(rel / n) for n in names if not (rel == Path(".") and n == MANIFEST)]
    info = {"format": MANIFEST_FORMAT, "what": what, "run_id": run_id,
            "files": sorted(files), "directories": sorted(dirs)}
    text = json.dumps(info, indent=1) + "\n"
    return atomic_write(d / MANIFEST, lambda fh: fh.write(text.encode()))


def read_manifest(directory) -> dict | None:
    """The manifest of ``directory`` (:func:`write_manifest`), or None where there is
    none or it is not one (unreadable, another format)."""
    f = Path(directory) / MANIFEST
    try:
        if not stat.S_ISREG(os.lstat(f).st_mode) or os.lstat(f).st_size > 16 << 20:
            return None
        info = json.loads(f.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    ok = (isinstance(info, dict) and info.get("format") == MANIFEST_FORMAT and isinstance(info.get("what"), str)
          and all(isinstance(info.get(k), list) for k in ("files", "directories")))
    return info if ok else None


#: the kind of folder that may sit inside a directory without that directory's list naming it:
#: the plots that ``bip-opt plot DIR`` draws into a results directory after its run (derived
#: data, drawn again from the results); any other folder with a list of its own (a results
#: directory written inside another) is foreign unless the directory's list names it
NESTED_KINDS = ("plot directory",)


def _is_locked(path: str) -> bool:
    """Whether a lock file is held by a running process (flock, as :class:`DirectoryLock`)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        return False
    except BlockingIOError:
        return True
    finally:
        os.close(fd)


def _leftover(entry, names: set) -> bool:
    """Whether ``entry`` is a lock file, staging or old directory of a sub-folder in
    ``names`` (``.<name>.lock``, ``.<name>.staging-<id>``, ``.<name>.old-<id>``) left by
    a killed run: bip-opt's own, which the next run into that sub-folder cleans up.  A
    lock still held is not (a run is writing there)."""
    n = entry.name
    for sub in names:
        if n == f".{sub}.lock" and entry.is_file(follow_symlinks=False):
            return not _is_locked(entry.path)
        if n.startswith((f".{sub}.staging-", f".{sub}.old-")) and entry.is_dir(follow_symlinks=False):
            return True
    return False


def foreign_entries(directory, what: str, listed=frozenset()) -> list[str] | None:
    """What in ``directory`` bip-opt did not write, for replacing it as a whole.

    Parameters
    ----------
    directory : path-like
    what : str
        The kind of directory the run writes ("results directory", ...).
    listed : set of str
        Paths (relative to ``directory``) that an enclosing directory's list names:
        they are ours too (a page written into a results directory's ``plots/``).

    Returns
    -------
    list of str or None
        None if the directory has no manifest of a ``what`` (it was not written by
        bip-opt, or by a version without manifests); else the relative paths of the
        entries no list names (empty: the directory is ours).  A listed name must still
        be what it was: a file a regular file, a folder a folder (a symbolic link is
        never ours).  A sub-folder with a list of its own is judged by it, and by the
        names the enclosing lists give it, if those lists name it or it is of a kind of
        :data:`NESTED_KINDS`; otherwise it is foreign as a whole.  The leftovers of a
        killed run into a sub-folder (its lock, its staging directory) are ours.
    """
    d = Path(directory)
    info = read_manifest(d)
    if info is None or info["what"] != what:
        return None
    files = set(info["files"]) | {x for x in listed if not x.endswith("/")}
    dirs = set(info["directories"]) | {x.rstrip("/") for x in listed if x.endswith("/")}
    foreign = []

    def visit(folder: Path, rel: Path):
        entries = sorted(os.scandir(folder), key=lambda e: e.name)
        subdirs = {e.name for e in entries if e.is_dir(follow_symlinks=False)}
        for entry in entries:
            r = rel / entry.name
            if r == Path(MANIFEST) or _leftover(entry, subdirs):
                continue
            if entry.is_dir(follow_symlinks=False):
                own = read_manifest(entry.path)
                named = str(r) in dirs
                if own is not None and (named or own["what"] in NESTED_KINDS):
                    prefix = str(r) + "/"
                    inner = {x[len(prefix):] for x in files if x.startswith(prefix)}
                    inner |= {x[len(prefix):] + "/" for x in dirs if x.startswith(prefix)}
                    sub = foreign_entries(entry.path, own["what"], frozenset(inner))
                    foreign.extend(str(r / x) for x in sub)
                elif named and own is None:
                    visit(Path(entry.path), r)
                else:
                    foreign.append(str(r) + "/")
            elif not (entry.is_file(follow_symlinks=False) and str(r) in files):
                foreign.append(str(r))

    visit(d, Path("."))
    return foreign


def not_ours(t: Path, what: str) -> str | None:
    """Why an existing, non-empty ``t`` may not be replaced by a run writing a ``what``
    (None: it may)."""
    foreign = foreign_entries(t, what)
    if foreign is None:
        other = read_manifest(t)
        if other is not None:
            return (f"{what} {t} is a bip-opt {other['what']}, not a {what}; it would be replaced as a whole: "
                    f"choose another directory")
        return (f"{what} {t} exists and was not written by bip-opt as a {what} (it has no {MANIFEST} file "
                f"list); it would be replaced as a whole: choose a new or empty directory (a directory written "
                f"by an older bip-opt, without a file list, is not replaced either: remove it yourself)")
    if foreign:
        more = f" and {len(foreign) - LISTED} more" if len(foreign) > LISTED else ""
        return (f"{what} {t} holds files that bip-opt did not write ({', '.join(foreign[:LISTED])}{more}); "
                f"it would be replaced as a whole and they would be lost: move them, or choose another directory")
    return None


class DirectoryLock:
    """The lock of a directory that one run writes: ``.<name>.lock`` beside it, held with ``flock``.

    :meth:`acquire` refuses at once (:class:`BipOptError` naming the directory, the pid and
    the run id of the holder) while another process holds it; the file then holds this
    process's pid and run id.  The kernel releases the lock when its process ends, however
    it ends, so a lock file left by a killed run does not block the next one.

    Parameters
    ----------
    target : pathlib.Path
        The directory (absolute, symbolic links resolved).
    what : str
        What it is, in the error message.
    run_id : str
    """

    def __init__(self, target: Path, what: str, run_id: str):
        self.target = Path(target)
        self.what = what
        self.run_id = run_id
        self.path = self.target.parent / f".{self.target.name}.lock"
        self._fd = None

    def acquire(self) -> None:
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, FILE_MODE)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise BipOptError(f"{self.what} {self.target} is being written by another run "
                                  f"({self._holder()}); wait for it to end or choose another directory") from None
            except BaseException:
                os.close(fd)
                raise
            # the file may have been removed by its previous holder meanwhile: lock the one in place
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        self._fd = fd
        info = {"pid": os.getpid(), "run_id": self.run_id, "target": str(self.target)}
        os.ftruncate(fd, 0)
        os.write(fd, (json.dumps(info) + "\n").encode())

    def _holder(self) -> str:
        try:
            info = json.loads(self.path.read_text())
            return f"pid {info['pid']}, run id {info['run_id']}, lock file {self.path}"
        except (OSError, ValueError, KeyError, TypeError):
            return f"lock file {self.path}"

    def release(self) -> None:
        """Remove the lock file and release the lock (nothing if not held)."""
        if self._fd is None:
            return
        with contextlib.suppress(OSError):
            os.unlink(self.path)
        os.close(self._fd)
        self._fd = None


class StagedDirectory:
    """Write a directory all-or-nothing: stage it beside the target, swap it in at the end.

    Used as a context manager::

        with StagedDirectory("results/walk") as stage:
            write files into stage.path
            stage.commit()        # the new directory replaces the old one

    On entry, ``target``'s parent is created if needed, a lock file
    ``.<name>.lock`` is taken beside it (a second writer refuses at once, naming the
    pid and run id of the first; the lock is released by the kernel if the process
    dies), and an empty staging directory ``.<name>.staging-<run id>`` is made beside
    it.  :meth:`commit` renames the old directory to ``.<name>.old-<run id>``, the
    staging directory to ``target``, and deletes the old one, with SIGINT/SIGTERM
    held back meanwhile.  Leaving the block without a commit (an exception, Ctrl-C)
    deletes the staging directory and the parents made on entry: ``target`` is as it
    was.  Leftovers of a run that was killed (SIGKILL) are cleaned up by the next one.

    Parameters
    ----------
    target : path-like
        The directory to write.  A symbolic link is followed (the link stays).
    what : str
        What it is, in error messages ("results directory", "plot directory").
    An existing, non-empty ``target`` is replaced only if it holds nothing but what
    its file list (:data:`MANIFEST`, written by :meth:`commit`) names and is of the
    same ``what``; otherwise entering raises :class:`BipOptError` naming the foreign
    entries (a run never deletes a file it did not write).  Entering also tries every
    operation the commit needs (a file in the staging directory, renaming ``target``
    away and back), so a directory that cannot be written or swapped is refused before
    any work.

    Attributes
    ----------
    target, path : pathlib.Path
        The final directory and the staging directory to write into.
    run_id : str
        See :func:`new_run_id`.
    """

    def __init__(self, target, what: str = "results directory"):
        self.given = target
        self.target = Path(os.path.realpath(target))
        self.what = what
        self.run_id = new_run_id()
        parent, name = self.target.parent, self.target.name
        self._lock = DirectoryLock(self.target, what, self.run_id)
        self.lock_path = self._lock.path
        self.path = parent / f".{name}.staging-{self.run_id}"
        self._old = parent / f".{name}.old-{self.run_id}"
        self._created = []
        self.committed = False

    # -- entry ----------------------------------------------------------------------
    def __enter__(self) -> "StagedDirectory":
        t = self.target
        if t == t.parent:
            raise BipOptError(f"cannot write {self.what} {t}: a root directory cannot be replaced")
        try:
            st = os.stat(t)
        except (FileNotFoundError, NotADirectoryError):  # a path through a file: make_dirs names the file
            st = None
        except OSError as exc:  # a symbolic link loop, no permission
            raise BipOptError(f"cannot write {self.what} {self.given}: {_reason(exc)}") from None
        if st is not None and not stat.S_ISDIR(st.st_mode):
            raise BipOptError(f"cannot write {self.what} {t}: it exists and is {_kind(st.st_mode)}, not a directory")
        self._created = make_dirs(t.parent, f"{self.what} {t}")
        try:
            with signals_deferred():
                self._lock.acquire()
                self._clean_leftovers()
                if t.is_dir() and any(t.iterdir()):
                    why = not_ours(t, self.what)
                    if why:
                        raise BipOptError(why)
                os.mkdir(self.path)
                os.chmod(self.path, DIR_MODE)
                self._try_commit()
        except BaseException as exc:
            self._abandon()
            if isinstance(exc, OSError):
                raise BipOptError(f"cannot write {self.what} {t}: {_reason(exc)}") from None
            raise
        return self

    def _try_commit(self):
        """Every operation of :meth:`commit`, tried before any work and undone: a file in
        the staging directory, ``target`` renamed away and back (an immutable directory,
        a mount point, a read-only file system refuse it), or the staging directory
        renamed to ``target`` and back where there is none.  Signals are held back."""
        fd, tmp = tempfile.mkstemp(dir=self.path, prefix=".probe.", suffix=".tmp")
        os.write(fd, b"bip-opt")
        os.close(fd)
        os.unlink(tmp)
        moved = (self.target, self._old) if self.target.exists() else (self.path, self.target)
        try:
            os.rename(*moved)
        except OSError as exc:
            raise BipOptError(f"cannot write {self.what} {self.given}: it could not be swapped in at the end "
                              f"(renaming {moved[0]} failed: {_reason(exc)})") from None
        os.rename(moved[1], moved[0])

    def _clean_leftovers(self):
        """Staging and old directories of runs that were killed (we hold the lock)."""
        name = self.target.name
        stale = [p for p in self.target.parent.iterdir()
                 if p.name.startswith((f".{name}.staging-", f".{name}.old-")) and p.is_dir()]
        olds = sorted(p for p in stale if p.name.startswith(f".{name}.old-"))
        if olds and not self.target.exists():
            # killed between the two renames of a commit: the old directory is the last complete one
            os.rename(olds[-1], self.target)
            stale.remove(olds[-1])
        for p in stale:
            shutil.rmtree(p, ignore_errors=True)

    # -- exit -----------------------------------------------------------------------
    def commit(self) -> Path:
        """Swap the staging directory in; returns ``target``."""
        write_manifest(self.path, self.what, self.run_id)
        with signals_deferred():
            had_old = self.target.exists()
            # checked again: a file put into the directory while the run worked is not ours either
            why = not_ours(self.target, self.what) if had_old and any(self.target.iterdir()) else None
            if why:
                kept = self.target.parent / f"{self.target.name}.new-{self.run_id}"
                os.rename(self.path, kept)
                self.committed = True  # nothing of ours left to clean: the new directory is kept
                raise BipOptError(f"{why}. It was left as it was; this run's results are in {kept}")
            if had_old:
                os.rename(self.target, self._old)
            os.rename(self.path, self.target)
            self.committed = True
            if had_old:
                shutil.rmtree(self._old, ignore_errors=True)
        return self.target

    def __exit__(self, exc_type, exc, tb):
        with signals_deferred():
            if self.committed:
                self._release()
            else:
                self._abandon()
        return False

    def _abandon(self):
        shutil.rmtree(self.path, ignore_errors=True)
        self._release()
        remove_dirs(self._created)

    def _release(self):
        self._lock.release()
