"""Shared helpers for the benchmark scripts: timing, hardware/version info, table and JSON output.

Benchmarks measure and print; they never assert a time.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import platform
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any


def hardware_info() -> dict[str, Any]:
    """CPU, core count, JAX backend and devices, and the versions of the main packages."""
    import jax

    info: dict[str, Any] = {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpu": _cpu_name(),
        "cpu_count": os.cpu_count(),
        "jax_backend": jax.default_backend(),
        "jax_devices": [str(d) for d in jax.devices()],
        "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    for mod in ("jax", "flax", "optax", "mujoco", "numpy"):
        try:
            info[mod] = __import__(mod).__version__
        except Exception:  # noqa: BLE001 - a missing package is reported, not fatal
            info[mod] = None
    return info


def code_commit() -> dict[str, Any]:
    """The commit of the code that ran (the study runner's record: ``VARP_JAX_COMMIT`` when set, for a
    ``git archive`` copy without ``.git``, else this repository's ``HEAD`` and whether tracked files
    differ from it; ``None`` where git cannot tell), read in the repository whatever the working
    directory (``benchmarks.all`` runs each script in a scratch directory)."""
    from experiments.study_harvest import git_info

    return git_info(Path(__file__).resolve().parents[1])


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def compiled_flops(fn: Callable[..., Any], *args: Any) -> float:
    """Floating-point operations of ``jax.jit(fn)(*args)`` as XLA's cost analysis of the compiled
    program counts them on this backend (nan where the backend gives none)."""
    import jax

    try:
        cost = jax.jit(fn).lower(*args).compile().cost_analysis()
    except Exception:  # a backend without cost analysis
        return float("nan")
    cost = cost[0] if isinstance(cost, list) else cost
    return float((cost or {}).get("flops", float("nan")))


def timeit(fn: Callable[[], Any], *, repeats: int = 3, warmup: int = 1) -> float:
    """Best wall-clock seconds of ``fn()`` over ``repeats`` runs after ``warmup`` runs.

    ``fn`` must block until its work is done (call ``jax.block_until_ready`` inside).
    """
    for _ in range(warmup):
        fn()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def tree_rss_mb(root: int) -> float:
    """Resident memory (MB) of process ``root`` and all its descendants, summed from ``/proc``
    (Linux). Pages shared between processes count once per process, so this is an upper bound."""
    kids: dict[int, list[int]] = {}
    pages: dict[int, int] = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            with open(f"/proc/{d}/statm") as f:
                pages[int(d)] = int(f.read().split()[1])
        except (OSError, ValueError, IndexError):  # the process ended meanwhile
            continue
        kids.setdefault(ppid, []).append(int(d))
    total, todo = 0, [root]
    while todo:
        p = todo.pop()
        total += pages.get(p, 0)
        todo += kids.get(p, [])
    return total * os.sysconf("SC_PAGE_SIZE") / 2**20


class PeakTreeRSS:
    """``with PeakTreeRSS() as m: ...`` samples :func:`tree_rss_mb` of this process every
    ``interval`` s in a thread; ``m.peak_mb`` is the largest sample (the env workers included, which
    ``ru_maxrss`` cannot sum: it gives the largest child only)."""

    def __init__(self, interval: float = 0.5, root: int | None = None):
        self.interval, self.root, self.peak_mb = interval, root or os.getpid(), 0.0
        self.peak_root_mb = 0.0  # the root process alone (ru_maxrss cannot say: a child inherits its
        # parent's high-water mark across fork and exec)

    def _sample(self) -> None:
        self.peak_mb = max(self.peak_mb, tree_rss_mb(self.root))
        with open(f"/proc/{self.root}/statm") as f:
            root = int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
        self.peak_root_mb = max(self.peak_root_mb, root)

    def __enter__(self) -> PeakTreeRSS:
        import threading

        self._stop = threading.Event()

        def loop() -> None:
            while not self._stop.wait(self.interval):
                self._sample()

        self._sample()
        self._thread = threading.Thread(target=loop, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stop.set()
        self._thread.join()
        self._sample()


@contextlib.contextmanager
def exclusive(lock_path: str | os.PathLike | None) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``lock_path`` (nothing when ``None``). Benchmarks started side
    by side on one machine compile in parallel and take turns only for their timed sections, so no
    timing shares the accelerator with another benchmark."""
    if lock_path is None:
        yield
        return
    with open(lock_path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def print_table(rows: list[dict[str, Any]], title: str = "") -> None:
    """Print ``rows`` (dicts with the same keys) as an aligned text table."""
    if title:
        print(f"\n== {title}")
    if not rows:
        print("(no rows)")
        return
    keys = list(rows[0].keys())
    fmt = lambda v: f"{v:,.1f}" if isinstance(v, float) else str(v)
    widths = {k: max(len(k), *(len(fmt(r.get(k, ""))) for r in rows)) for k in keys}
    print("  ".join(k.rjust(widths[k]) for k in keys))
    for r in rows:
        print("  ".join(fmt(r.get(k, "")).rjust(widths[k]) for k in keys))


def write_json(name: str, rows: list[dict[str, Any]], out_dir: str | os.PathLike = "runs/benchmarks",
               **extra: Any) -> Path:
    """Write ``{"benchmark": name, "code": {"commit", "dirty"}, "hardware": ..., "rows": rows, **extra}``
    to ``out_dir/name.json``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{name}.json"
    doc = {"benchmark": name, "code": code_commit(), "hardware": hardware_info(), "rows": rows, **extra}
    path.write_text(json.dumps(doc, indent=2))
    print(f"wrote {path}")
    return path
