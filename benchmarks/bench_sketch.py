"""Sketch benchmark: jitted projection throughput and OpenCV drawing time per image.

Projection: ``project`` of N trajectories x 500 steps (N = 1, 64, 4096; ``--full`` adds 16384)
with one camera, and ``project_batched`` with one camera per trajectory, timed after compilation
with ``block_until_ready``. Drawing: ``draw`` of one 500-step path (subsampled to 100 points, with
circles and outline) on 224x224 and 480x480 frames. Default: < 30 s on 2 cores. Prints tables and
writes ``runs/benchmarks/bench_sketch.json``. Never asserts a time.
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.common import print_table, timeit, write_json
from varp_jax.camera import Camera
from varp_jax.sketch import SketchStyle, draw, project, project_batched

STEPS = 500


def _camera(size: int) -> Camera:
    return Camera.from_pose(np.array([0.0, -1.5, 1.0]), np.array([0.0, 1.0, -0.6]),
                            np.array([0.0, 0.0, 1.0]), 45.0, size, size)


def _paths(n: int, seed: int = 0) -> np.ndarray:
    """``[n, STEPS, 3]`` random-walk paths around the origin."""
    rng = np.random.default_rng(seed)
    return (np.cumsum(rng.normal(0, 0.005, (n, STEPS, 3)), axis=1)).astype(np.float32)


def bench_project(counts: tuple[int, ...], repeats: int) -> list[dict]:
    cam = _camera(224)
    rows = []
    for n in counts:
        pts = jax.device_put(_paths(n))
        t = timeit(lambda p=pts: jax.block_until_ready(project(p, cam)), repeats=repeats)
        cams = jax.tree.map(lambda x, k=n: jnp.broadcast_to(x, (k, *jnp.shape(x))), cam)
        row = {"trajectories": n, "points": n * STEPS, "project_ms": 1e3 * t,
               "project_Mpts_per_s": n * STEPS / t / 1e6}
        tb = timeit(lambda p=pts, c=cams: jax.block_until_ready(project_batched(p, c)), repeats=repeats)
        row |= {"batched_ms": 1e3 * tb, "batched_Mpts_per_s": n * STEPS / tb / 1e6}
        rows.append(row)
    return rows


def bench_draw(sizes: tuple[int, ...], repeats: int) -> list[dict]:
    rows = []
    for size in sizes:
        cam = _camera(size)
        uv, vis = project(_paths(1, seed=1)[0] * 3, cam)
        uv, vis = np.asarray(uv), np.asarray(vis)
        frame = np.random.default_rng(0).integers(0, 255, (size, size, 3), np.uint8)
        row = {"size": size, "visible": int(vis.sum())}
        for name, style in (("draw_ms", SketchStyle()), ("draw_500pts_ms", SketchStyle(max_points=0))):
            row[name] = 1e3 * timeit(lambda s=style, f=frame, u=uv, v=vis: draw(f, u, v, s),
                                     repeats=repeats * 5)
        rows.append(row)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--full", action="store_true", help="larger sizes and more repeats")
    args = ap.parse_args()
    counts = (1, 64, 4096, 16384) if args.full else (1, 64, 4096)
    repeats = 10 if args.full else 3
    proj = bench_project(counts, repeats)
    print_table(proj, f"project, {STEPS} steps per trajectory (jitted, {jax.default_backend()})")
    drw = bench_draw((224, 480), repeats)
    print_table(drw, "draw one 500-step path (OpenCV, LINE_AA)")
    write_json("bench_sketch", proj + drw, full=args.full)


if __name__ == "__main__":
    main()
