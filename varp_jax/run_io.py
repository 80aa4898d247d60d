"""What a run writes: checkpoints (orbax, atomic), metrics (JSON lines + TensorBoard), and the run
directory's lock (the labels a run stores: :mod:`varp_jax.labelling.cache`).

Checkpoints: ``checkpoints/step_<N>/`` holds ``jax/`` (orbax: SAC and reward-model parameters,
optimiser states, the PRNG key) and ``host.pkl`` (replay buffer, preference buffer, episode
store, query schedule, numpy RNG, counters). A checkpoint is written under a temporary name and
renamed into place only when complete, then ``LATEST`` is replaced atomically, so a crash while
writing never leaves a broken latest checkpoint. The two newest are kept; the temporary directory of
a writer that died mid-write is removed by the next save.

A run directory is written by one process at a time: :func:`run_dir_lock` holds ``<out>/.lock``
(``flock``, released by the kernel when the process dies, so a killed run leaves no stale lock).
"""

from __future__ import annotations

import contextlib
import json
import os
import pickle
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
            fcntl.flock(f, fcntl.LOCK_UN)
            f.close()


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


class Checkpointer:
    """Atomic periodic checkpoints under ``root`` (see module docstring)."""

    def __init__(self, root: str | Path, keep: int = 2):
        self.root, self.keep = Path(root), keep

    def latest(self) -> Path | None:
        f = self.root / "LATEST"
        if not f.exists():
            return None
        p = self.root / f.read_text().strip()
        return p if (p / "host.pkl").exists() else None

    def save(self, step: int, jax_state: Any, host_state: dict[str, Any]) -> Path:
        import orbax.checkpoint as ocp

        self.root.mkdir(parents=True, exist_ok=True)
        final = self.root / f"step_{step:09d}"
        self.remove_stale()
        tmp = self.root / f".tmp_step_{step:09d}_{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        ckptr = ocp.StandardCheckpointer()
        ckptr.save((tmp / "jax").absolute(), jax_state)
        ckptr.wait_until_finished()
        with open(tmp / "host.pkl", "wb") as f:
            pickle.dump(host_state, f, protocol=pickle.HIGHEST_PROTOCOL)
            f.flush()
            os.fsync(f.fileno())
        shutil.rmtree(final, ignore_errors=True)
        os.replace(tmp, final)
        latest_tmp = self.root / ".LATEST.tmp"
        latest_tmp.write_text(final.name)
        os.replace(latest_tmp, self.root / "LATEST")
        for old in sorted(self.root.glob("step_*"))[:-self.keep]:
            shutil.rmtree(old, ignore_errors=True)
        return final

    def remove_stale(self) -> list[Path]:
        """Remove the temporary directories of writers that died mid-write (a hard stop or a kill
        during a save; they can hold a replay buffer's worth of data). Those of live processes stay.
        Returns what was removed."""
        gone = []
        for t in self.root.glob(".tmp_step_*_*"):
            pid = t.name.rsplit("_", 1)[-1]
            if pid.isdigit() and int(pid) != os.getpid() and not _pid_alive(int(pid)):
                shutil.rmtree(t, ignore_errors=True)
                gone.append(t)
        return gone

    def restore(self, like_jax_state: Any) -> tuple[Any, dict[str, Any]]:
        """``(jax_state, host_state)`` of the latest checkpoint; ``like_jax_state`` gives the structure:
        a pytree, or a function of the host state returning one (when the structure depends on what
        was saved, e.g. a buffer's capacity)."""
        import jax
        import orbax.checkpoint as ocp

        path = self.latest()
        if path is None:
            raise FileNotFoundError(f"no checkpoint under {self.root}")
        with open(path / "host.pkl", "rb") as f:
            host = pickle.load(f)
        like = like_jax_state(host) if callable(like_jax_state) else like_jax_state
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, like)
        jax_state = ocp.StandardCheckpointer().restore((path / "jax").absolute(), abstract)
        return jax_state, host


class MetricsLog:
    """``<kind>.jsonl`` files (``metrics``, ``eval``) plus TensorBoard events in ``tb/``."""

    def __init__(self, out: str | Path, tensorboard: bool = True):
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self._tb = None
        if tensorboard:
            try:
                from tensorboardX import SummaryWriter

                self._tb = SummaryWriter(str(self.out / "tb"))
            except ImportError:  # optional on machines without tensorboardX
                self._tb = None

    def write(self, kind: str, row: dict[str, Any]) -> None:
        row = {"time": time.time(), **row}
        with open(self.out / f"{kind}.jsonl", "a") as f:
            f.write(json.dumps(row, default=_jsonable) + "\n")
        if self._tb is not None:
            for k, v in row.items():
                if isinstance(v, int | float) and k not in ("step", "time") and np.isfinite(v):
                    self._tb.add_scalar(f"{kind}/{k}", v, row["step"])

    def read(self, kind: str) -> list[dict[str, Any]]:
        """The rows of ``<kind>.jsonl`` so far (see :func:`read_jsonl`)."""
        return read_jsonl(self.out / f"{kind}.jsonl")

    def truncate_after(self, step: int) -> None:
        """Drop rows logged after ``step`` (a resumed run re-logs them; nothing is duplicated)."""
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
            path.write_text("".join(x + "\n" for x in keep))

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()
            self._tb = None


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
