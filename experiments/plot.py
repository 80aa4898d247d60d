"""Plot runs: ``python -m experiments.plot RUN_DIR... [--out DIR]``.

Reads each run directory written by ``experiments/run.py`` (``config.json``, ``eval.jsonl``,
``metrics.jsonl``, optionally ``pref_accuracy.json``), groups the runs by (task, method, lam, backend) from
``config.json`` so that several seeds of one configuration become one curve (mean, with a min-max
or standard-deviation band), and writes PNGs to ``--out``:

* ``success.png``: evaluation success rate against steps (only tasks that report success);
* ``return.png``: evaluation return (solid) and training episode return (dashed) against steps;
* ``misalignment.png``: reward misalignment (metrics.jsonl ``misalignment``) against steps;
* ``pref_accuracy.png``: preference accuracy by true-return-gap bin (bars), from ``pref_accuracy.json``
  (``{"edges": [...], "accuracy": [...], "count": [...]}``) where a run has one.

A directory that holds no ``config.json`` but has run directories inside is expanded to them.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import tyro

from varp_jax.run_io import read_jsonl

FIGSIZE = (6.4, 4.0)  # inches
DPI = 100  # -> 640 x 400 pixel images

GroupKey = tuple[str, str, float, str]  # task, method, lam, backend ("cpu" or "mjx")


@dataclass
class Run:
    """One run directory, read."""

    path: Path
    config: dict[str, Any]
    eval: list[dict[str, Any]] = field(default_factory=list)
    metrics: list[dict[str, Any]] = field(default_factory=list)
    pref_accuracy: dict[str, list[float]] | None = None

    @property
    def key(self) -> GroupKey:
        """(task, method, lam, backend): the configuration this run is one seed of (runs written before
        the MJX backend have no ``backend``: the CPU one)."""
        c = self.config
        method = c.get("run", {}).get("method", c.get("method", "?"))
        return (str(c.get("task", "?")), str(method), float(c.get("lam", 0.0) or 0.0),
                str(c.get("backend", "cpu")))

    @property
    def seed(self) -> int:
        return int(self.config.get("run", {}).get("seed", self.config.get("seed", 0)))


def load_run(path: str | Path) -> Run:
    """Read a run directory (``config.json`` required; missing logs read as empty)."""
    p = Path(path)
    cfg_file = p / "config.json"
    if not cfg_file.exists():
        raise FileNotFoundError(f"{p} is not a run directory (no config.json)")
    pa_file = p / "pref_accuracy.json"
    return Run(path=p, config=json.loads(cfg_file.read_text()), eval=read_jsonl(p / "eval.jsonl"),
               metrics=read_jsonl(p / "metrics.jsonl"),
               pref_accuracy=json.loads(pa_file.read_text()) if pa_file.exists() else None)


def find_runs(paths: Iterable[str | Path]) -> list[Path]:
    """Run directories among ``paths``; a folder without ``config.json`` is searched one level down."""
    found: list[Path] = []
    for x in paths:
        p = Path(x)
        if (p / "config.json").exists():
            found.append(p)
        elif p.is_dir():
            found.extend(sorted(q for q in p.iterdir() if (q / "config.json").exists()))
        else:
            raise FileNotFoundError(f"{p}: no such run directory")
    return found


def group_runs(runs: Sequence[Run]) -> dict[GroupKey, list[Run]]:
    """Runs grouped by (task, method, lam, backend), groups and seeds in a stable order."""
    groups: dict[GroupKey, list[Run]] = {}
    for r in runs:
        groups.setdefault(r.key, []).append(r)
    return {k: sorted(v, key=lambda r: r.seed) for k, v in sorted(groups.items())}


def series(rows: Sequence[dict[str, Any]], name: str) -> tuple[np.ndarray, np.ndarray]:
    """(steps, values) of the rows that have a finite ``name``; later rows win on repeated steps."""
    pts: dict[int, float] = {}
    for row in rows:
        v = row.get(name)
        if isinstance(v, int | float) and np.isfinite(v) and "step" in row:
            pts[int(row["step"])] = float(v)
    steps = np.asarray(sorted(pts), dtype=np.int64)
    return steps, np.asarray([pts[s] for s in steps], dtype=np.float64)


def aggregate(curves: Sequence[tuple[np.ndarray, np.ndarray]], band: Literal["minmax", "std"] = "minmax"
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """Mean and band of several (steps, values) curves on their common step range.

    The curves are interpolated onto the union of their steps inside the range all of them cover
    (seeds log at the same steps, so usually nothing is interpolated). Returns
    ``(steps, mean, low, high)`` or ``None`` when no curve has a point.
    """
    curves = [(s, v) for s, v in curves if len(s)]
    if not curves:
        return None
    lo, hi = max(s[0] for s, _ in curves), min(s[-1] for s, _ in curves)
    if lo > hi:  # disjoint ranges: fall back to the longest curve alone
        curves = [max(curves, key=lambda c: c[0][-1] - c[0][0])]
        lo, hi = curves[0][0][0], curves[0][0][-1]
    grid = np.unique(np.concatenate([s[(s >= lo) & (s <= hi)] for s, _ in curves]))
    ys = np.stack([np.interp(grid, s, v) for s, v in curves])
    mean = ys.mean(0)
    if band == "std":
        sd = ys.std(0)
        return grid, mean, mean - sd, mean + sd
    return grid, mean, ys.min(0), ys.max(0)


def _label(key: GroupKey, n: int) -> str:
    task, method, lam, backend = key
    where = "" if backend == "cpu" else f" [{backend.upper()}]"
    return f"{task} {method} λ={lam:g}{where}" + (f" ({n} seeds)" if n > 1 else "")


def _new_figure():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=FIGSIZE, dpi=DPI)
    return plt, fig, ax


def _save(plt: Any, fig: Any, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)  # no bbox_inches="tight": every image has the same size
    plt.close(fig)
    return path


def plot_curves(groups: dict[GroupKey, list[Run]], specs: Sequence[tuple[str, str, str]], ylabel: str,
                title: str, path: Path, band: Literal["minmax", "std"] = "minmax") -> Path | None:
    """One figure: for each group and each ``(source, column, style)`` in ``specs`` (source ``eval``
    or ``metrics``), the mean over seeds with a shaded band. ``None`` (no file) if nothing to plot."""
    plt, fig, ax = _new_figure()
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    drawn = 0
    for gi, (key, runs) in enumerate(groups.items()):
        colour = colours[gi % len(colours)]
        for source, column, style in specs:
            agg = aggregate([series(getattr(r, source), column) for r in runs], band)
            if agg is None:
                continue
            x, mean, low, high = agg
            suffix = "" if len(specs) == 1 else f" [{'eval' if source == 'eval' else 'train'}]"
            ax.plot(x, mean, style, color=colour, label=_label(key, len(runs)) + suffix,
                    marker="o" if len(x) == 1 else None)
            if len(runs) > 1:
                ax.fill_between(x, low, high, color=colour, alpha=0.2, linewidth=0)
            drawn += 1
    if not drawn:
        plt.close(fig)
        return None
    ax.set_xlabel("environment steps")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    return _save(plt, fig, path)


def plot_pref_accuracy(groups: dict[GroupKey, list[Run]], path: Path) -> Path | None:
    """Bars: preference accuracy per return-gap bin (mean over the group's runs; whiskers min-max)."""
    have = {k: [r.pref_accuracy for r in v if r.pref_accuracy] for k, v in groups.items()}
    have = {k: v for k, v in have.items() if v}
    if not have:
        return None
    plt, fig, ax = _new_figure()
    width = 0.8 / len(have)
    edges_ref: list[float] | None = None
    for gi, (key, tables) in enumerate(have.items()):
        edges = [float(e) for e in tables[0]["edges"]]
        acc = np.asarray([[np.nan if a is None else float(a) for a in t["accuracy"]] for t in tables
                          if len(t["accuracy"]) == len(edges) - 1], dtype=np.float64)
        if edges_ref is None:
            edges_ref = edges
        mean = np.nanmean(acc, 0) if np.isfinite(acc).any() else np.full(acc.shape[1], np.nan)
        x = np.arange(len(mean)) + (gi - (len(have) - 1) / 2) * width
        err = None
        if len(acc) > 1:
            err = np.stack([mean - np.nanmin(acc, 0), np.nanmax(acc, 0) - mean])
        ax.bar(x, np.nan_to_num(mean), width=width, yerr=err, capsize=2, label=_label(key, len(tables)))
    assert edges_ref is not None
    ax.set_xticks(np.arange(len(edges_ref) - 1))
    ax.set_xticklabels([f"{a:g}-{b:g}" for a, b in zip(edges_ref[:-1], edges_ref[1:], strict=True)],
                       rotation=30, fontsize=7)
    ax.set_ylim(0, 1.05)
    ax.axhline(0.5, color="grey", linestyle=":", linewidth=1)
    ax.set_xlabel("true return gap |R(a) - R(b)|")
    ax.set_ylabel("preference accuracy")
    ax.set_title("Preference accuracy by return gap")
    ax.legend(fontsize=7, loc="lower right")
    return _save(plt, fig, path)


def make_plots(run_dirs: Sequence[str | Path], out: str | Path,
               band: Literal["minmax", "std"] = "minmax") -> list[Path]:
    """Write every plot the runs have data for into ``out``; returns the files written."""
    runs = [load_run(p) for p in find_runs(run_dirs)]
    if not runs:
        raise SystemExit("error: no run directories given (each needs a config.json)")
    groups = group_runs(runs)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = [
        plot_curves(groups, [("eval", "eval_success", "-")], "success rate", "Evaluation success",
                    out / "success.png", band),
        plot_curves(groups, [("eval", "eval_return", "-"), ("metrics", "episode_return", "--")], "return",
                    "Return (eval: solid, training episodes: dashed)", out / "return.png", band),
        plot_curves(groups, [("metrics", "misalignment", "-")], "misalignment",
                    "Reward misalignment (pairs ordered against the true return)", out / "misalignment.png",
                    band),
        plot_pref_accuracy(groups, out / "pref_accuracy.png"),
    ]
    return [p for p in written if p is not None]


@dataclass(frozen=True)
class PlotArgs:
    """Plot one or more run directories."""

    runs: Annotated[tuple[str, ...], tyro.conf.Positional]
    """Run directories (or folders of run directories)."""
    out: str = "plots"
    """Folder for the PNGs."""
    band: Literal["minmax", "std"] = "minmax"
    """Spread over seeds: min-max or mean +- one standard deviation."""


def main(args: PlotArgs) -> list[Path]:
    files = make_plots(args.runs, args.out, args.band)
    for f in files:
        print(f)
    if not files:
        print("nothing to plot (no eval.jsonl / metrics.jsonl rows)")
    return files


if __name__ == "__main__":
    main(tyro.cli(PlotArgs, description=__doc__))
