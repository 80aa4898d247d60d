"""Device-time profiles from ``jax.profiler`` traces: which kernels take the time.

:func:`trace` runs a function under ``jax.profiler.trace(..., create_perfetto_trace=True)`` and
:func:`top_kernels` reads the Perfetto JSON it writes (``plugins/profile/<run>/perfetto_trace.json.gz``):
the complete events (``"ph": "X"``) of the processes whose name contains ``device`` (``/device:GPU:0``
and the like; on a CPU-only machine the host's XLA ops instead), summed by name. Used by
``python -m benchmarks.bench_sac --full --profile``.
"""

from __future__ import annotations

import gzip
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any


def trace(fn: Callable[[], Any], out_dir: str | Path, *, repeats: int = 3) -> Path:
    """Run ``fn()`` once to warm up, then ``repeats`` times under the profiler; the trace's path."""
    import jax

    fn()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    before = set(out_dir.rglob("perfetto_trace.json.gz"))
    with jax.profiler.trace(str(out_dir), create_perfetto_trace=True):
        for _ in range(repeats):
            fn()
    for _ in range(50):  # the file is written when the trace context closes; wait for it briefly
        new = sorted(set(out_dir.rglob("perfetto_trace.json.gz")) - before)
        if new:
            return new[-1]
        time.sleep(0.1)
    raise FileNotFoundError(f"jax.profiler wrote no perfetto_trace.json.gz under {out_dir}")


def _load(path: str | Path) -> list[dict]:
    path = Path(path)
    raw = gzip.open(path, "rt").read() if path.suffix == ".gz" else path.read_text()
    data = json.loads(raw)
    return data["traceEvents"] if isinstance(data, dict) else data


def top_kernels(path: str | Path, *, top: int = 15, process_contains: str | None = None) -> dict[str, Any]:
    """The kernels of a Perfetto trace by total time.

    ``process_contains`` picks the processes whose name contains it (case-insensitive); ``None``: the
    device processes (a name containing ``device``, e.g. ``/device:GPU:0``) if there are any, else
    every process. Within them only the CUDA-stream lines count when there are any. Returns
    ``{"process": [names], "lines": [stream names] or "all", "total_us": ..., "events": n,
    "kernels": [{"name", "count", "total_us", "mean_us", "share"}, ...]}``, largest totals first.
    """
    events = _load(path)
    names = {e["pid"]: e.get("args", {}).get("name", "") for e in events
             if e.get("ph") == "M" and e.get("name") == "process_name"}
    if process_contains is None:
        chosen = {p for p, n in names.items() if "device" in n.lower()} or set(names) | {
            e.get("pid") for e in events if e.get("ph") == "X"}
    else:
        chosen = {p for p, n in names.items() if process_contains.lower() in n.lower()}
    # a device process holds several lines (XLA modules, XLA ops, one per CUDA stream): the kernels
    # are on the stream lines, so only those count when there are any (else the ops would count twice)
    threads = {(e["pid"], e.get("tid")): e.get("args", {}).get("name", "") for e in events
               if e.get("ph") == "M" and e.get("name") == "thread_name" and e.get("pid") in chosen}
    streams = {k for k, n in threads.items() if "stream" in n.lower()}
    sums: dict[str, list[float]] = {}
    for e in events:
        if e.get("ph") != "X" or e.get("pid") not in chosen:
            continue
        if streams and (e["pid"], e.get("tid")) not in streams:
            continue
        s = sums.setdefault(e.get("name", "?"), [0, 0.0])
        s[0] += 1
        s[1] += float(e.get("dur", 0.0))
    total = sum(v[1] for v in sums.values())
    rows = [{"name": n, "count": c, "total_us": t, "mean_us": t / c, "share": t / total if total else 0.0}
            for n, (c, t) in sums.items()]
    rows.sort(key=lambda r: -r["total_us"])
    return {"process": sorted(names.get(p, str(p)) for p in chosen),
            "lines": sorted({threads[k] for k in streams}) or "all", "total_us": total,
            "events": sum(r["count"] for r in rows), "kernels": rows[:top]}
