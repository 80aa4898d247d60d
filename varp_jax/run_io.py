"""What a run writes: checkpoints (orbax, atomic), metrics (JSON lines + TensorBoard), and the run
directory's lock (the labels a run stores: :mod:`varp_jax.labelling.cache`).

Checkpoints: ``checkpoints/step_<N>/`` holds ``jax/`` (orbax: SAC and reward-model parameters,
optimiser states, the PRNG key), ``host.pkl`` (replay buffer, preference buffer, episode
store, query schedule, numpy RNG, counters) and ``checksums.json`` (the size and SHA-256 of every
other file in it). A checkpoint is written under a temporary name and renamed into place only when
complete, then ``LATEST`` is replaced atomically, so a crash while writing never leaves a broken
latest checkpoint. The two newest are kept; the temporary directory of a writer that died mid-write
is removed by the next save and by a resume. A resume restores the newest checkpoint that is whole
(its checksums match; one written before checksums existed is accepted if it loads) and skips a
damaged one with a warning (:meth:`Checkpointer.restore`).

A write that fails (no space, no permission, an I/O error) in a checkpoint, a ``.jsonl`` log, the
TensorBoard events or the label cache raises :class:`RunWriteError`, once, in the training thread:
``experiments.run`` prints its :meth:`~RunWriteError.report` and exits with :data:`EX_IOERR` (74).

A run directory is written by one process at a time: :func:`run_dir_lock` holds ``<out>/.lock``
(``flock``, released by the kernel when the process dies, so a killed run leaves no stale lock).
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import itertools
import json
import logging
import os
import pickle
import re
import shlex
import shutil
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np


def enable_compile_cache(path: str | os.PathLike | None) -> str | None:
    """Turn on JAX's persistent compilation cache in ``path`` (created if needed) and return the
    directory in use. ``JAX_COMPILATION_CACHE_DIR``, when set, wins (JAX reads it itself); an empty
    ``path`` leaves the cache off. Programs that compile in under a second are not stored (JAX's
    default threshold)."""
    env = os.environ.get("JAX_COMPILATION_CACHE_DIR")
    if env:
        return env
    if not path:
        return None
    import jax

    p = Path(path).expanduser().absolute()
    p.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(p))
    return str(p)


class RunDirBusy(RuntimeError):
    """Another live process holds the run directory's lock (see :func:`run_dir_lock`)."""


@contextlib.contextmanager
def run_dir_lock(dirs: Iterable[str | os.PathLike]) -> Iterator[None]:
    """Hold an exclusive lock on ``<dir>/.lock`` of every directory in ``dirs`` (created if needed)
    for the block. Two processes in one run directory (``--resume`` started twice, say) would
    interleave checkpoints and metrics rows; the second is refused with :class:`RunDirBusy`, naming
    the first one's pid. A no-op where ``fcntl`` is missing (Windows)."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    held: list[Any] = []
    try:
        for d in dirs:
            d = Path(d)
            d.mkdir(parents=True, exist_ok=True)
            f = open(d / ".lock", "a+")  # held open (and locked) until the block ends
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                f.seek(0)
                who = f.read().strip() or "unknown"
                f.close()
                raise RunDirBusy(f"{d} is in use by another process (pid {who}); wait for it to "
                                 f"finish or stop it, or choose another --out") from None
            f.seek(0)
            f.truncate()
            f.write(f"{os.getpid()}\n")
            f.flush()
            held.append(f)
        yield
    finally:
        for f in held:
            with contextlib.suppress(OSError):
                f.truncate(0)  # no longer names this process (see holds_run_dir)
            fcntl.flock(f, fcntl.LOCK_UN)
            f.close()


def _lock_pid(d: str | os.PathLike) -> str:
    """What ``<d>/.lock`` names (:func:`run_dir_lock` writes the holder's pid there and clears it on
    release): the pid as text, ``""`` when it names nobody or there is no lock file."""
    try:
        return (Path(d) / ".lock").read_text().strip()
    except OSError:
        return ""


def holds_run_dir(d: str | os.PathLike) -> bool:
    """Whether this process holds ``<d>/.lock`` (:func:`run_dir_lock`); then no other process writes
    ``d``."""
    return _lock_pid(d) == str(os.getpid())


def run_dir_holder(d: str | os.PathLike) -> int | None:
    """The pid of another live process that holds ``<d>/.lock`` (:func:`run_dir_lock`), or None: no
    lock file, no pid in it, or a pid no longer alive (a process killed before its release). Read
    without taking the lock, so a process starting in ``d`` meanwhile is never refused because of the
    check."""
    pid = _lock_pid(d)
    if not pid.isdigit() or int(pid) == os.getpid():
        return None
    return int(pid) if _pid_alive(int(pid)) else None


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


class RunInterrupted(KeyboardInterrupt):
    """A run stopped by SIGINT or SIGTERM after writing a checkpoint at ``step`` (continue it with
    ``--resume``). A ``KeyboardInterrupt``, so ``except Exception`` does not swallow it."""

    def __init__(self, step: int, signame: str, checkpoints: list[str]):
        self.step, self.signame, self.checkpoints = step, signame, checkpoints
        super().__init__(f"{signame}: stopped at step {step:,} after writing a checkpoint "
                         f"({', '.join(checkpoints)}); continue with --resume")


class GracefulStop:
    """Context manager: the first SIGINT/SIGTERM sets :attr:`signame` (the loop then checkpoints at
    its next safe point and raises :class:`RunInterrupted`); a second one interrupts at once with a
    plain ``KeyboardInterrupt`` (no checkpoint: the run resumes from the latest one). Only installs
    handlers in the main thread; restores the previous ones on exit.

    ``resume_hint()`` says where a run stopped at once would resume (e.g. "the checkpoint at step
    2,000"); :meth:`doing` names long work in progress (a feedback session, an evaluation) so that the
    first signal's message says what the checkpoint waits for."""

    def __init__(self, resume_hint: Callable[[], str] | None = None) -> None:
        self.signame: str | None = None
        self.busy: tuple[str, float] | None = None  # (what, its start on time.monotonic())
        self._hint = resume_hint
        self._old: dict[int, Any] = {}

    def __enter__(self) -> GracefulStop:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    @contextlib.contextmanager
    def doing(self, what: str) -> Iterator[None]:
        """Within it, a first signal's message names ``what`` as the work the checkpoint waits for."""
        prev, self.busy = self.busy, (what, time.monotonic())
        try:
            yield
        finally:
            self.busy = prev

    def resume_hint(self) -> str:
        try:
            return self._hint() if self._hint is not None else "the latest checkpoint"
        except Exception:  # noqa: BLE001 - only a message: never fail inside a signal handler
            return "the latest checkpoint"

    def _handle(self, signum: int, frame: Any) -> None:
        name = signal.Signals(signum).name
        if self.signame is not None:
            raise KeyboardInterrupt(f"second {name}: stopped at once without a checkpoint; --resume "
                                    f"continues from {self.resume_hint()}")
        self.signame = name
        if self.busy is None:
            print(f"\n{name}: writing a checkpoint at the next safe step, then stopping "
                  f"(send it again to stop at once)", file=sys.stderr, flush=True)
            return
        what, t = self.busy
        print(f"\n{name}: {what} is under way ({time.monotonic() - t:.0f} s so far); the checkpoint is "
              f"written when it ends, then the run stops. Send {name} again to stop at once without a "
              f"checkpoint (--resume then continues from {self.resume_hint()}).", file=sys.stderr,
              flush=True)

    def __exit__(self, *exc: Any) -> None:
        for sig, handler in self._old.items():
            signal.signal(sig, handler)
        self._old = {}


class NonFiniteError(RuntimeError):
    """A loss became NaN or inf; the run stops and the last good checkpoint stays intact."""


#: the exit code of ``experiments.run`` when a write of the run fails (``sysexits.h``'s EX_IOERR)
EX_IOERR = 74


class RunDirError(Exception):
    """A run directory's files stop the run (a write failed, or no checkpoint loads): ``report(resume)``
    is the whole message for the user, ``exit_code`` what ``experiments.run`` exits with."""

    exit_code = 1

    def report(self, resume: str | None = None) -> str:
        return f"error: {self}"


def _size(n: float) -> str:
    for unit in ("bytes", "kB", "MB", "GB"):
        if abs(n) < 1000 or unit == "GB":
            return f"{n:,.0f} {unit}" if unit == "bytes" else f"{n:,.1f} {unit}"
        n /= 1000
    return f"{n:,.1f} TB"  # pragma: no cover - unreachable


def _free_bytes(path: Path) -> int | None:
    """Free bytes (for this user) on the filesystem of ``path`` or of its nearest existing parent."""
    for p in (path, *path.parents):
        try:
            return shutil.disk_usage(p).free
        except OSError:
            continue
    return None


_OS_ERROR_CODE = re.compile(r"os_error_code='?(\d+)")
#: tensorstore's (orbax's writer's) status names for failed writes, where it gives no errno
_STATUS_ERRNO = {"RESOURCE_EXHAUSTED": errno.ENOSPC, "PERMISSION_DENIED": errno.EACCES,
                 "DATA_LOSS": errno.EIO}


def write_errno(e: BaseException) -> int | None:
    """The errno of a failed write in ``e`` or its causes: an ``OSError``'s, or the one orbax/tensorstore
    writes into its message (``ValueError: RESOURCE_EXHAUSTED: ... [os_error_code='28']``); ``None``
    when ``e`` is not a failed write."""
    seen: set[int] = set()
    x: BaseException | None = e
    while x is not None and id(x) not in seen:
        seen.add(id(x))
        if isinstance(x, OSError):
            return x.errno if x.errno is not None else errno.EIO
        msg = str(x)
        if (m := _OS_ERROR_CODE.search(msg)) is not None:
            return int(m.group(1))
        for status, code in _STATUS_ERRNO.items():
            if msg.startswith(status):
                return code
        x = x.__cause__ or x.__context__
    return None


class RunWriteError(RunDirError, OSError):
    """A write of the run failed (no space, no permission, an I/O error): ``what`` (e.g. "the checkpoint
    at step 1,500") into ``path``; ``needed`` bytes (where known), ``free`` bytes on that filesystem
    (measured when raised), ``run_dir`` the run whose checkpoints :meth:`report` names, ``removed`` what
    was cleaned up. An ``OSError`` with the failed write's errno."""

    exit_code = EX_IOERR

    def __init__(self, what: str, path: str | os.PathLike, cause: BaseException, *,
                 run_dir: str | os.PathLike | None = None, needed: int | None = None,
                 removed: str | None = None, code: int | None = None) -> None:
        code = code if code is not None else (write_errno(cause) or errno.EIO)
        self.what, self.path, self.cause = what, Path(path), cause
        self.run_dir = Path(run_dir) if run_dir is not None else None
        self.needed, self.removed = needed, removed
        self.free = _free_bytes(self.path.parent)
        super().__init__(code, os.strerror(code), str(self.path))

    def __str__(self) -> str:
        return f"could not write {self.what}: {self.strerror} [Errno {self.errno}] ({self.path})"

    def __reduce__(self) -> Any:  # OSError's would call __init__ with (errno, strerror, filename)
        return (RunWriteError, (self.what, self.path, self.cause),
                {"run_dir": self.run_dir, "needed": self.needed, "removed": self.removed, "free": self.free})

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)

    def last_checkpoint(self) -> Path | None:
        """The checkpoint ``LATEST`` names now in ``run_dir`` (where ``--resume`` continues)."""
        return Checkpointer(self.run_dir / "checkpoints").latest() if self.run_dir is not None else None

    def report(self, resume: str | None = None) -> str:
        """The message for the user: what failed and where, the space needed and free, what was kept,
        the last good checkpoint and (``resume``) the command that continues the run."""
        lines = [f"error: {self}"]
        short = self.needed is not None and self.free is not None and self.free < self.needed
        if self.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG) or short:
            need = f"it needs about {_size(self.needed)}; " if self.needed is not None else ""
            free = f"{_size(self.free)} is free" if self.free is not None else "the free space is unknown"
            lines.append(f"  space: {need}{free} on that filesystem (after removing what this write left)")
        if self.removed:
            lines.append(f"  removed: {self.removed}")
        if self.run_dir is not None:
            lines.append(f"  kept: the rows of {self.run_dir}/*.jsonl, its TensorBoard events and "
                         f"labels.jsonl as written so far (each write is flushed as it is made)")
            last = self.last_checkpoint()
            lines.append(f"  the last good checkpoint is step {_step_of(last):,} ({last})" if last is not None
                         else "  no checkpoint has been written yet: a resume starts at step 0")
        writable = "make the run directory writable"
        fix = {errno.ENOSPC: "free some space", errno.EDQUOT: "free some space (a quota is full)",
               errno.EACCES: writable, errno.EPERM: writable,
               errno.EROFS: "make the filesystem writable"}.get(self.errno, "fix the cause")
        lines.append(f"  to continue: {fix}, then run" + (f"\n    {resume}" if resume else " with --resume"))
        return "\n".join(lines)


def resume_command(argv: list[str]) -> str:
    """The shell command that resumes the run started with ``argv`` (``experiments.run``'s arguments)."""
    args = list(argv) if "--resume" in argv else [*argv, "--resume"]
    return shlex.join(["python", "-m", "experiments.run", *args])


class NoCheckpointLoads(RunDirError, FileNotFoundError):
    """``--resume`` found checkpoints, and none of them loads (each is named with why)."""


class CheckpointDamaged(Exception):
    """A checkpoint is not whole: a file missing, of another size or with another SHA-256 than written."""


def _append(path: Path, data: bytes, what: str, run_dir: Path | None) -> None:
    """Append ``data`` to ``path`` in whole (a write that fails is cut off again, so the file keeps only
    whole lines), or raise :class:`RunWriteError`."""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    except OSError as e:
        raise RunWriteError(what, path, e, run_dir=run_dir, needed=len(data)) from e
    try:
        start = os.fstat(fd).st_size
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
    except OSError as e:
        with contextlib.suppress(OSError):
            os.ftruncate(fd, start)
        raise RunWriteError(what, path, e, run_dir=run_dir, needed=len(data)) from e
    finally:
        os.close(fd)


def _replace_text(path: Path, text: str, what: str, run_dir: Path | None) -> None:
    """Replace ``path``'s contents atomically (a failed write leaves the old file as it was)."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with open(tmp, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise RunWriteError(what, path, e, run_dir=run_dir, needed=len(text.encode())) from e


class _Digest:
    """A binary file object that hashes (SHA-256) and counts what goes through it; ``sink`` may be
    ``None`` (only count: how big a pickle would be)."""

    def __init__(self, sink: Any = None) -> None:
        self.sink, self.sha, self.size = sink, hashlib.sha256(), 0

    def write(self, b: Any) -> int:
        if self.sink is not None:
            self.sink.write(b)
            self.sha.update(b)
        n = memoryview(b).nbytes
        self.size += n
        return n


def _file_digest(path: Path) -> dict[str, Any]:
    with open(path, "rb") as f:
        return {"size": os.fstat(f.fileno()).st_size, "sha256": hashlib.file_digest(f, "sha256").hexdigest()}


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):  # not every filesystem lets a directory be opened
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _closed_loop_callback(u: Any) -> bool:
    """Whether an unraisable exception is a tensorstore write's completion callback finding orbax's
    event loop closed: after one write of a save fails, orbax closes the loop and the other writes'
    callbacks each print ``RuntimeError: Event loop is closed`` with a traceback (up to one per array)."""
    return (isinstance(u.exc_value, RuntimeError) and str(u.exc_value) == "Event loop is closed"
            and u.exc_traceback is not None and any(
                f.f_code.co_name == "call_soon_threadsafe" for f, _ in _walk_tb(u.exc_traceback)))


def _walk_tb(tb: Any) -> Iterator[Any]:
    while tb is not None:
        yield tb.tb_frame, tb.tb_lineno
        tb = tb.tb_next


def _quiet_closed_loop() -> Callable[[], None]:
    """Drop :func:`_closed_loop_callback`'s exceptions (every other unraisable exception goes to the
    previous hook); returns the function that puts the previous hook back. After a failed save it stays:
    the callbacks go on coming after the save has raised."""
    previous = sys.unraisablehook
    if getattr(previous, "_drops_closed_loop", False):
        return lambda: None

    def hook(u: Any) -> None:
        if not _closed_loop_callback(u):
            previous(u)

    hook._drops_closed_loop = True  # type: ignore[attr-defined]
    sys.unraisablehook = hook

    def restore() -> None:
        if sys.unraisablehook is hook:
            sys.unraisablehook = previous

    return restore


@contextlib.contextmanager
def _orbax_errors_held() -> Iterator[list[logging.LogRecord]]:
    """Hold back the errors orbax logs from its writer threads (with a traceback each) while a save
    runs, and the closed event loop's callbacks (:func:`_quiet_closed_loop`): a failed save is reported
    once, by :class:`RunWriteError`; after one that succeeded the held records are logged after all."""
    held: list[logging.LogRecord] = []

    def keep(record: logging.LogRecord) -> bool:
        if record.levelno >= logging.ERROR:
            held.append(record)
            return False
        return True

    logger = logging.getLogger("absl")
    logger.addFilter(keep)
    restore = _quiet_closed_loop()
    try:
        yield held
    finally:
        logger.removeFilter(keep)
    restore()  # the save succeeded: no callbacks of failed writes to come


CHECKSUMS = "checksums.json"
_STEP_DIR = re.compile(r"step_(\d{9})")


def _step_of(path: Path) -> int:
    return int(path.name.removeprefix("step_"))


def _remove_tree(path: Path, within_s: float = 10.0, settle_s: float = 0.2) -> None:
    """Remove ``path`` until it stays gone for ``settle_s`` (after one write of an orbax save fails, its
    other writer threads go on a while and may create their directories again under a tree being
    removed: seen on a slower CPU), for at most ``within_s`` seconds."""
    deadline = time.monotonic() + within_s
    while True:
        shutil.rmtree(path, ignore_errors=True)
        time.sleep(settle_s)
        if not path.exists() or time.monotonic() > deadline:
            return


class Checkpointer:
    """Atomic periodic checkpoints under ``root`` (see module docstring)."""

    def __init__(self, root: str | Path, keep: int = 2):
        self.root, self.keep = Path(root), keep
        self.skipped: list[tuple[Path, str]] = []  # set by restore: the damaged checkpoints passed over
        self.restored: Path | None = None  # set by restore: the checkpoint it loaded

    def latest(self) -> Path | None:
        f = self.root / "LATEST"
        if not f.exists():
            return None
        p = self.root / f.read_text().strip()
        return p if (p / "host.pkl").exists() else None

    def save(self, step: int, jax_state: Any, host_state: dict[str, Any]) -> Path:
        """Write the checkpoint of ``step``; a write that fails removes what it wrote and raises
        :class:`RunWriteError` (``LATEST`` still names the last good checkpoint)."""
        import jax
        import orbax.checkpoint as ocp

        final = self.root / f"step_{step:09d}"
        tmp = self.root / f".tmp_step_{step:09d}_{os.getpid()}"
        target = tmp
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            self.remove_stale()
            shutil.rmtree(tmp, ignore_errors=True)
            tmp.mkdir()
            target = tmp / "jax"
            with _orbax_errors_held() as held:
                ckptr = ocp.StandardCheckpointer()
                ckptr.save(target.absolute(), jax_state)
                ckptr.wait_until_finished()
            for record in held:
                logging.getLogger("absl").handle(record)
            target = tmp / "host.pkl"
            with open(target, "wb") as f:
                digest = _Digest(f)
                pickle.dump(host_state, digest, protocol=pickle.HIGHEST_PROTOCOL)
                f.flush()
                os.fsync(f.fileno())
            files = {"host.pkl": {"size": digest.size, "sha256": digest.sha.hexdigest()}}
            for p in sorted((tmp / "jax").rglob("*")):
                if p.is_file():
                    files[p.relative_to(tmp).as_posix()] = _file_digest(p)
            target = tmp / CHECKSUMS
            with open(target, "w") as f:
                json.dump({"algorithm": "sha256", "step": step, "files": files}, f, indent=1)
                f.flush()
                os.fsync(f.fileno())
            _fsync_dir(tmp)
            target = final
            shutil.rmtree(final, ignore_errors=True)
            os.replace(tmp, final)
            target = self.root / "LATEST"
            self._point_latest(final)
        except BaseException as e:
            _remove_tree(tmp)
            if target == self.root / "LATEST":  # complete, but LATEST could not name it: keep them in step
                shutil.rmtree(final, ignore_errors=True)
            if not isinstance(e, Exception) or (code := write_errno(e)) is None:
                raise
            needed = None
            with contextlib.suppress(Exception):  # the checkpoint's size: its pickle's, plus the arrays'
                counter = _Digest()
                pickle.dump(host_state, counter, protocol=pickle.HIGHEST_PROTOCOL)
                needed = counter.size + sum(int(getattr(x, "nbytes", 0)) for x in jax.tree.leaves(jax_state))
            raise RunWriteError(f"the checkpoint at step {step:,}", target, e, run_dir=self.root.parent,
                                needed=needed, code=code,
                                removed=f"the unfinished checkpoint {tmp}") from None
        for old in self._step_dirs():
            if _step_of(old) > step:  # a resume from an earlier checkpoint left the run's later ones behind
                shutil.rmtree(old, ignore_errors=True)
        for old in sorted(self._step_dirs())[:-self.keep]:
            shutil.rmtree(old, ignore_errors=True)
        return final

    def _point_latest(self, path: Path) -> None:
        """Replace ``LATEST`` atomically with the name of ``path``."""
        latest_tmp = self.root / ".LATEST.tmp"
        with open(latest_tmp, "w") as f:
            f.write(path.name)
            f.flush()
            os.fsync(f.fileno())
        os.replace(latest_tmp, self.root / "LATEST")
        _fsync_dir(self.root)

    def _step_dirs(self) -> list[Path]:
        if not self.root.is_dir():
            return []
        return [p for p in self.root.iterdir() if _STEP_DIR.fullmatch(p.name) and p.is_dir()]

    def remove_stale(self, everyone: bool = False, own: bool = False) -> list[Path]:
        """Remove the temporary directories of writers that died mid-write (a hard stop or a kill
        during a save; they can hold a replay buffer's worth of data). Those of live processes stay,
        unless ``everyone`` (the caller holds the run directory: any other writer is gone); this
        process's own only with ``own`` (no save of it is under way). Returns what was removed."""
        gone = []
        for t in self.root.glob(".tmp_step_*_*"):
            pid = t.name.rsplit("_", 1)[-1]
            mine = pid == str(os.getpid())
            if everyone or (own and mine) or (pid.isdigit() and not mine and not _pid_alive(int(pid))):
                shutil.rmtree(t, ignore_errors=True)
                gone.append(t)
        return gone

    def candidates(self) -> list[Path]:
        """The checkpoints a resume may restore, in the order it tries them: the one ``LATEST`` names,
        then the earlier ones, newest first (all of them, newest first, when ``LATEST`` names none)."""
        dirs = sorted(self._step_dirs(), reverse=True)
        f = self.root / "LATEST"
        name = f.read_text().strip() if f.is_file() else ""
        first = [d for d in dirs if d.name == name]
        if not first:
            return dirs
        return first + [d for d in dirs if d.name < name]

    def verify(self, path: Path) -> bool:
        """Check the checkpoint at ``path`` as a whole against its ``checksums.json``: every file written
        there, of the size and SHA-256 it was written with. ``True`` when checked; ``False`` for one
        written before checksums (only its files' presence is checked). Raises
        :class:`CheckpointDamaged` saying what is wrong."""
        for part in ("host.pkl", "jax"):
            if not (path / part).exists():
                raise CheckpointDamaged(f"{part} is missing")
        if not (path / CHECKSUMS).exists():
            return False
        try:
            files = json.loads((path / CHECKSUMS).read_text())["files"]
            if not isinstance(files, dict) or "host.pkl" not in files:
                raise ValueError("it lists no host.pkl")
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise CheckpointDamaged(f"{CHECKSUMS} is unreadable ({e!r})") from None
        for rel, want in files.items():
            p = path / rel
            if not p.is_file():
                raise CheckpointDamaged(f"{rel} is missing")
            got = _file_digest(p)
            if got["size"] != want["size"]:
                raise CheckpointDamaged(f"{rel} is {got['size']:,} bytes, {want['size']:,} were written "
                                        f"(cut short or overwritten)")
            if got["sha256"] != want["sha256"]:
                raise CheckpointDamaged(f"{rel} does not match the SHA-256 it was written with (changed "
                                        f"bytes)")
        return True

    def restore(self, like_jax_state: Any) -> tuple[Any, dict[str, Any]]:
        """``(jax_state, host_state)`` of the newest checkpoint that loads (see :meth:`candidates`);
        ``like_jax_state`` gives the structure: a pytree, or a function of the host state returning one
        (when the structure depends on what was saved, e.g. a buffer's capacity).

        Each checkpoint is checked as a whole first (:meth:`verify`); a damaged one is skipped with a
        warning on stderr and listed in :attr:`skipped` (``(path, why)``), and ``LATEST`` is pointed at
        the one restored (:attr:`restored`). A checkpoint without checksums (written by an earlier
        version) is skipped in the same way if its files do not load; one whose checksums match is
        whole, so an error loading it (e.g. a structure that changed) is raised as it is. Raises
        ``FileNotFoundError`` without checkpoints, :class:`NoCheckpointLoads` when none loads."""
        import jax
        import orbax.checkpoint as ocp

        self.skipped, self.restored = [], None
        tried = self.candidates()
        if not tried:
            raise FileNotFoundError(f"no checkpoint under {self.root}")

        def skip(path: Path, why: str) -> None:
            self.skipped.append((path, why))
            print(f"warning: skipped the checkpoint {path.name} ({path}): {why}", file=sys.stderr, flush=True)

        for path in tried:
            try:
                checked = self.verify(path)
            except CheckpointDamaged as e:
                skip(path, str(e))
                continue
            try:
                with open(path / "host.pkl", "rb") as f:
                    host = pickle.load(f)
            except Exception as e:
                if checked:
                    raise
                skip(path, f"host.pkl does not load ({type(e).__name__}: {e}; no checksums: written by an "
                           f"earlier version)")
                continue
            like = like_jax_state(host) if callable(like_jax_state) else like_jax_state
            abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, like)
            try:
                jax_state = ocp.StandardCheckpointer().restore((path / "jax").absolute(), abstract)
            except Exception as e:
                if checked:
                    raise
                skip(path, f"jax/ does not load ({type(e).__name__}: {str(e)[:300]}; no checksums: written "
                           f"by an earlier version)")
                continue
            if not checked:
                print(f"note: the checkpoint {path.name} has no checksums (written by an earlier version); "
                      f"it loaded, unverified")
            if self.latest() != path:  # a damaged one was skipped, or LATEST was missing
                try:
                    self._point_latest(path)
                except OSError as e:
                    raise RunWriteError(f"{self.root / 'LATEST'} (to name {path.name})", self.root / "LATEST",
                                        e, run_dir=self.root.parent) from e
            self.restored = path
            return jax_state, host
        raise NoCheckpointLoads(f"no checkpoint under {self.root} loads; tried, newest first:\n" + "\n".join(
            f"  {p.name}: {why}" for p, why in self.skipped))


_TB_FILES = itertools.count()


class MetricsLog:
    """``<kind>.jsonl`` files (``metrics``, ``eval``, ``events``) plus TensorBoard events in ``tb/``.

    Every row is written whole and flushed when it is written (the ``.jsonl`` line with one ``write``
    that a failure cuts off again; the TensorBoard events synchronously, in this thread, and flushed).
    A failed write raises :class:`RunWriteError` once; the TensorBoard file is not written after."""

    def __init__(self, out: str | Path, tensorboard: bool = True):
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self._tb = None
        self._tb_path: Path | None = None
        self._failed = False
        if tensorboard:
            try:
                from tensorboardX.event_file_writer import EventsWriter
            except ImportError:  # optional on machines without tensorboardX
                return
            try:
                (self.out / "tb").mkdir(exist_ok=True)
                # a file of its own (the name has the second it was made in: a resume within that second
                # would otherwise start the same file again)
                self._tb = EventsWriter(str(self.out / "tb" / "events"), f".{os.getpid()}.{next(_TB_FILES)}")
                self._tb_path = Path(self._tb._file_name)
                self._tb.flush()
            except OSError as e:
                self._failed = True
                raise RunWriteError("the TensorBoard events", self.out / "tb", e, run_dir=self.out) from e

    def write(self, kind: str, row: dict[str, Any]) -> None:
        row = {"time": time.time(), **row}
        line = (json.dumps(row, default=_jsonable) + "\n").encode()
        _append(self.out / f"{kind}.jsonl", line, f"a row of {kind}.jsonl at step {row.get('step', 0):,}",
                self.out)
        if self._tb is not None:
            self._tb_write(kind, row)

    def _tb_write(self, kind: str, row: dict[str, Any]) -> None:
        from tensorboardX.proto.event_pb2 import Event
        from tensorboardX.proto.summary_pb2 import Summary

        values = [Summary.Value(tag=f"{kind}/{k}", simple_value=float(v)) for k, v in row.items()
                  if isinstance(v, int | float) and k not in ("step", "time") and np.isfinite(v)]
        if not values:
            return
        try:
            event = Event(wall_time=row["time"], step=int(row["step"]), summary=Summary(value=values))
            self._tb.write_event(event)
            self._tb.flush()
        except OSError as e:
            self._failed = True
            tb, self._tb = self._tb, None
            with contextlib.suppress(OSError):
                tb.close()
            raise RunWriteError(f"the TensorBoard events at step {row['step']:,}", self._tb_path, e,
                                run_dir=self.out) from e

    def read(self, kind: str) -> list[dict[str, Any]]:
        """The rows of ``<kind>.jsonl`` so far (see :func:`read_jsonl`)."""
        return read_jsonl(self.out / f"{kind}.jsonl")

    def truncate_after(self, step: int) -> None:
        """Drop rows logged after ``step`` (a resumed run re-logs them; nothing is duplicated). Each file
        is replaced atomically: a write that fails leaves it as it was."""
        for path in self.out.glob("*.jsonl"):
            if path.name == "labels.jsonl":
                continue
            keep = []
            for line in path.read_text().splitlines():
                try:
                    if json.loads(line).get("step", 0) <= step:
                        keep.append(line)
                except json.JSONDecodeError:
                    continue  # a torn last line from the crash
            _replace_text(path, "".join(x + "\n" for x in keep),
                          f"{path.name} (its rows up to step {step:,})", self.out)

    def close(self) -> None:
        """Flush and close the TensorBoard file (idempotent; never raises: a failure after the rows were
        written and flushed is only said)."""
        if self._tb is not None:
            tb, self._tb = self._tb, None
            try:
                tb.close()
            except OSError as e:
                if not self._failed:
                    print(f"warning: could not close the TensorBoard events file {self._tb_path}: {e}",
                          file=sys.stderr)


def read_jsonl(path: str | Path) -> list[dict[str, Any]]:
    """The rows of a ``.jsonl`` log: none when the file does not exist; a torn line (the last one of a
    killed run) is skipped."""
    path = Path(path)
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    return str(x)
