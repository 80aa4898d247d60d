"""The report of a study: ``python -m experiments.study report results/NAME --out docs/results/NAME/``.

Reads only ``results/NAME/CELL/seed<k>/`` (config.json, eval.jsonl, metrics.jsonl, summary.json, as
``experiments.study run`` harvests them) and the study file; writes ``report.md`` and PNGs into the
output folder, with ``results.csv`` (every seed) and ``summary.csv`` (mean and std per cell; both
``experiments/study_tables.py``). The statistics (``docs/studies.md``):

* a seed is *finished* when its summary.json exists, else *partial* (listed with the steps it reached);
  only finished seeds enter the final values and the claims; curves use every seed that logged a step;
* the final value of a seed is the mean of its last ``final_evals`` evaluations (study file; default 1);
* intervals are 95% percentile bootstraps over seeds (``N_BOOT`` resamples, RNG seed ``BOOT_SEED``,
  so the report is the same every time); none for fewer than two seeds;
* claim verdicts: :func:`verdict` (rules in ``RULES``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from experiments.study_file import METRICS, Cell, Claim, Study
from experiments.study_tables import COLUMNS, cell_summary, seed_rows, tables_md, write_csv
from varp_jax.run_io import read_jsonl

N_BOOT = 10_000
N_BOOT_CURVE = 2_000
BOOT_SEED = 0
LEVEL = 0.95

RULES = """\
* **relative_gain** (treatment vs baseline on a metric): measured = mean_t / mean_b - 1 over the
  finished seeds, with a 95% bootstrap interval (seeds of both cells resampled independently).
  **yes** if the interval's lower bound is above 0 and the point estimate reaches the claimed lower
  end (`low`); **partly** if the point estimate is above 0 but the interval includes 0 or the point
  falls short of `low`; **no** otherwise. Undefined (no verdict) when the baseline's mean is <= 0.
* **lower** (treatment's metric below the baseline's): measured = mean_t - mean_b with a 95% bootstrap
  interval. **yes** if the upper bound is below 0; **partly** if the point estimate is below 0 but the
  interval includes 0; **no** otherwise.
* **less_than** (a cell's metric below `value`): measured = the mean with its 95% interval. **yes** if
  the upper bound is below `value`; **partly** if the mean is below `value` but the upper bound is not;
  **no** otherwise.
* **value** (a cell's metric in [`low`, `high`]): **yes** if the mean lies in the range; **partly** if
  the mean does not but its 95% interval overlaps the range; **no** otherwise.
* A claim whose cells have no results says **not run**; one where a cell has fewer finished seeds
  than the study's `min_seeds` says **n < min_seeds: no verdict** (the measured value is still shown).
* Metrics: `return` / `success` are the evaluation's `eval_return` / `eval_success`; `misalignment`
  and `episode_return` come from metrics.jsonl; each seed's value is the mean of its last
  `final_evals` rows with the field. `return_drop` / `success_drop`: a seed's largest fall of the
  evaluation curve below its running maximum (smaller = more stable learning).
"""


# ---------------------------------------------------------------------------------- statistics


def bootstrap_mean(values: Sequence[float], *, n_boot: int = N_BOOT, seed: int = BOOT_SEED,
                   level: float = LEVEL) -> tuple[float, float | None, float | None]:
    """``(mean, low, high)``: the mean over seeds and its percentile-bootstrap interval (seeds drawn
    with replacement ``n_boot`` times). ``low``/``high`` are None for fewer than two values."""
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        raise ValueError("bootstrap of no values")
    mean = float(v.mean())
    if v.size < 2:
        return mean, None, None
    rng = np.random.default_rng(seed)
    means = v[rng.integers(0, v.size, (n_boot, v.size))].mean(1)
    a = (1 - level) / 2
    lo, hi = np.quantile(means, [a, 1 - a])
    return mean, float(lo), float(hi)


def bootstrap_two(t: Sequence[float], b: Sequence[float], stat: str, *, n_boot: int = N_BOOT,
                  seed: int = BOOT_SEED, level: float = LEVEL
                  ) -> tuple[float | None, float | None, float | None]:
    """A two-cell statistic and its percentile-bootstrap interval: ``ratio`` (mean_t / mean_b - 1) or
    ``diff`` (mean_t - mean_b); the two cells' seeds are resampled independently. The point is None
    (undefined) for ``ratio`` when mean_b <= 0; the interval is None unless both cells have 2+ seeds."""
    tv, bv = np.asarray(t, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if tv.size == 0 or bv.size == 0:
        raise ValueError("bootstrap of no values")

    def f(mt: np.ndarray, mb: np.ndarray) -> np.ndarray:
        if stat == "ratio":
            with np.errstate(divide="ignore", invalid="ignore"):
                return np.where(mb > 0, mt / np.where(mb > 0, mb, 1.0) - 1.0, np.nan)
        return mt - mb

    point = float(f(np.asarray(tv.mean()), np.asarray(bv.mean())))
    if not math.isfinite(point):
        return None, None, None
    if tv.size < 2 or bv.size < 2:
        return point, None, None
    rng = np.random.default_rng(seed)
    mt = tv[rng.integers(0, tv.size, (n_boot, tv.size))].mean(1)
    mb = bv[rng.integers(0, bv.size, (n_boot, bv.size))].mean(1)
    s = f(mt, mb)
    s = s[np.isfinite(s)]
    if s.size < n_boot // 2:  # the baseline's mean is often <= 0 under resampling: no interval
        return point, None, None
    a = (1 - level) / 2
    lo, hi = np.quantile(s, [a, 1 - a])
    return point, float(lo), float(hi)


def verdict(kind: str, point: float | None, lo: float | None, hi: float | None, *, low: float | None = None,
            high: float | None = None, value: float | None = None) -> str:
    """``yes`` / ``partly`` / ``no`` (``RULES``), or ``undefined`` when the point is None. Without an
    interval (one seed) the interval conditions count as not met."""
    if point is None:
        return "undefined"
    if kind == "relative_gain":
        if point <= 0:
            return "no"
        if lo is not None and lo > 0 and point >= (low if low is not None else 0.0):
            return "yes"
        return "partly"
    if kind == "lower":
        if point >= 0:
            return "no"
        return "yes" if hi is not None and hi < 0 else "partly"
    if kind == "less_than":
        assert value is not None
        if point >= value:
            return "no"
        return "yes" if hi is not None and hi < value else "partly"
    if kind == "value":
        assert low is not None and high is not None
        if low <= point <= high:
            return "yes"
        if lo is not None and hi is not None and lo <= high and hi >= low:
            return "partly"
        return "no"
    raise ValueError(f"unknown claim kind {kind!r}")


# ---------------------------------------------------------------------------------- results


@dataclass
class SeedResult:
    seed: int
    config: dict[str, Any]
    eval: list[dict[str, Any]]
    metrics: list[dict[str, Any]]
    finished: bool
    summary: dict[str, Any] = field(default_factory=dict)
    """summary.json of a finished seed (``{}`` otherwise)."""

    @property
    def steps(self) -> int:
        """The last step logged (eval or metrics)."""
        return max((int(r["step"]) for r in (*self.eval, *self.metrics) if "step" in r), default=0)


@dataclass
class CellResult:
    cell: Cell
    seeds: list[SeedResult] = field(default_factory=list)

    @property
    def finished(self) -> list[SeedResult]:
        return [s for s in self.seeds if s.finished]

    @property
    def partial(self) -> list[SeedResult]:
        return [s for s in self.seeds if not s.finished]


def load_cell(results: Path, cell: Cell) -> CellResult:
    """The seeds of a cell under ``results/CELL/seed<k>`` (none when the folder does not exist)."""
    out = CellResult(cell)
    d = results / cell.name
    if not d.is_dir():
        return out
    for p in sorted(d.glob("seed*"), key=lambda q: int(q.name[4:]) if q.name[4:].isdigit() else -1):
        if not p.name[4:].isdigit() or not (p / "config.json").exists():
            continue
        conf = json.loads((p / "config.json").read_text())
        done = (p / "summary.json").exists()
        summary = json.loads((p / "summary.json").read_text()) if done else {}
        out.seeds.append(SeedResult(seed=int(p.name[4:]), config=conf, eval=read_jsonl(p / "eval.jsonl"),
                                    metrics=read_jsonl(p / "metrics.jsonl"), finished=done,
                                    summary=summary if isinstance(summary, dict) else {}))
    return out


def _column(s: SeedResult, source: str, column: str) -> list[tuple[int, float]]:
    """(step, value) rows of a seed with a finite ``column``; later rows win on a repeated step."""
    pts: dict[int, float] = {}
    for r in s.eval if source == "eval" else s.metrics:
        v = r.get(column)
        if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) and "step" in r:
            pts[int(r["step"])] = float(v)
    return sorted(pts.items())


def seed_value(s: SeedResult, metric: str, final_evals: int = 1) -> float | None:
    """A seed's value of ``metric`` (``METRICS``): the mean of its last ``final_evals`` rows, or its
    largest fall below the running maximum for the ``*_drop`` metrics. None without rows."""
    source, column, how = METRICS[metric]
    rows = [v for _, v in _column(s, source, column)]
    if not rows:
        return None
    if how == "drop":
        best, drop = -math.inf, 0.0
        for v in rows:
            best = max(best, v)
            drop = max(drop, best - v)
        return drop
    return float(np.mean(rows[-final_evals:]))


def cell_values(c: CellResult, metric: str, final_evals: int) -> list[float]:
    """The metric's value of each finished seed that has one."""
    return [v for s in c.finished if (v := seed_value(s, metric, final_evals)) is not None]


def primary_metric(cells: Sequence[CellResult]) -> str:
    """``success`` for tasks that report it (MetaWorld), else ``return``."""
    return "success" if any(_column(s, "eval", "eval_success") for c in cells for s in c.seeds) else "return"


# ---------------------------------------------------------------------------------- claims


@dataclass
class ClaimResult:
    claim: Claim
    measured: str
    verdict: str


def _fmt(x: float | None, pct: bool = False) -> str:
    if x is None:
        return "-"
    return f"{x * 100:+.1f}%" if pct else f"{x:.4g}"


def _interval(lo: float | None, hi: float | None, pct: bool = False) -> str:
    if lo is None or hi is None:
        return "no interval (n < 2)"
    if pct:
        return f"[{lo * 100:+.1f}%, {hi * 100:+.1f}%]"
    return f"[{lo:.4g}, {hi:.4g}]"


def evaluate_claim(claim: Claim, cells: dict[str, CellResult], study: Study) -> ClaimResult:
    names = [n for n in (claim.treatment, claim.baseline, claim.cell) if n]
    vals = {n: cell_values(cells[n], claim.metric, study.final_evals) for n in names}
    empty = [n for n in names if not cells[n].seeds]
    if empty:
        return ClaimResult(claim, f"{', '.join(empty)}: not run", "not run")
    nodata = [n for n in names if not vals[n]]
    if nodata:
        return ClaimResult(claim, f"{', '.join(nodata)}: no finished seed with {claim.metric}",
                           "no data: no verdict")
    ns = ", ".join(f"{n} n={len(vals[n])}" for n in names)
    if claim.kind in ("relative_gain", "lower"):
        stat = "ratio" if claim.kind == "relative_gain" else "diff"
        pct = stat == "ratio"
        p, lo, hi = bootstrap_two(vals[claim.treatment], vals[claim.baseline], stat)
        mt, mb = float(np.mean(vals[claim.treatment])), float(np.mean(vals[claim.baseline]))
        what = "gain" if pct else "difference"
        if p is None:
            measured = f"{what} undefined (baseline mean {mb:.4g} <= 0; treatment {mt:.4g}) ({ns})"
        else:
            measured = (f"{what} {_fmt(p, pct)}, 95% CI {_interval(lo, hi, pct)} "
                        f"({claim.metric}: {mt:.4g} vs {mb:.4g}; {ns})")
    else:
        p, lo, hi = bootstrap_mean(vals[claim.cell])
        measured = f"{claim.metric} {p:.4g}, 95% CI {_interval(lo, hi)} ({ns})"
    v = verdict(claim.kind, p, lo, hi, low=claim.low, high=claim.high, value=claim.value)
    if any(len(vals[n]) < study.min_seeds for n in names):
        v = "n < min_seeds: no verdict"
    elif v == "undefined":
        v = "undefined: no verdict"
    return ClaimResult(claim, measured, v)


def _claim_text(c: Claim) -> str:
    if c.kind == "relative_gain":
        upto = f" (to {_fmt(c.high, True)})" if c.high is not None else ""
        target = f"gain >= {_fmt(c.low, True)}{upto}"
    elif c.kind == "lower":
        target = "below the baseline"
    elif c.kind == "less_than":
        target = f"< {c.value:g}"
    else:
        target = f"in [{c.low:g}, {c.high:g}]"
    cells = (f"`{c.treatment}` vs `{c.baseline}`" if c.treatment else f"`{c.cell}`")
    return f"{c.text} ({c.kind}: {cells}, {c.metric} {target})"


# ---------------------------------------------------------------------------------- curves


def curve(c: CellResult, source: str, column: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(steps, mean, low, high) over the seeds that logged each step; the band is a 95% bootstrap
    interval over those seeds (the mean itself where only one did)."""
    by_step: dict[int, list[float]] = {}
    for s in c.seeds:
        for step, v in _column(s, source, column):
            by_step.setdefault(step, []).append(v)
    steps = np.asarray(sorted(by_step), dtype=np.int64)
    mean, lo, hi = [], [], []
    for i, st in enumerate(steps):
        m, a, b = bootstrap_mean(by_step[int(st)], n_boot=N_BOOT_CURVE, seed=BOOT_SEED + i)
        mean.append(m)
        lo.append(m if a is None else a)
        hi.append(m if b is None else b)
    return steps, np.asarray(mean), np.asarray(lo), np.asarray(hi)


def plot_task(task: str, cells: Sequence[CellResult], source: str, column: str, ylabel: str,
              path: Path) -> Path | None:
    """One PNG: each cell's mean curve with its bootstrap band; None (no file) if nothing to draw."""
    from experiments.plot import _new_figure, _save

    plt, fig, ax = _new_figure()
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    drawn = 0
    for i, c in enumerate(cells):
        x, m, lo, hi = curve(c, source, column)
        if not len(x):
            continue
        col = colours[i % len(colours)]
        ax.plot(x, m, color=col, label=f"{c.cell.label} (n={len(c.seeds)})",
                marker="o" if len(x) == 1 else None)
        ax.fill_between(x, lo, hi, color=col, alpha=0.2, linewidth=0)
        drawn += 1
    if not drawn:
        plt.close(fig)
        return None
    ax.set_xlabel("environment steps")
    ax.set_ylabel(ylabel)
    ax.set_title(f"{task}: {ylabel.split(' (')[0]} (mean over seeds, 95% bootstrap band)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    return _save(plt, fig, path)


# ---------------------------------------------------------------------------------- report


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header),
            *("| " + " | ".join(r) + " |" for r in rows)]


def final_rows(cells: Sequence[CellResult], metric: str, study: Study) -> list[list[str]]:
    """The final-performance table's rows: cell, mean, interval, n finished/requested, steps reached,
    partial seeds."""
    rows = []
    for c in cells:
        vals = cell_values(c, metric, study.final_evals)
        steps = [s.steps for s in c.finished]
        partial = ", ".join(f"seed {s.seed} at {s.steps:,}" for s in c.partial) or "-"
        if not c.seeds:
            rows.append([f"`{c.cell.name}`", "not run", "-", f"0/{len(study.seeds)}", "-", "-"])
            continue
        if vals:
            m, lo, hi = bootstrap_mean(vals)
            mean, ci = f"{m:.4g}", _interval(lo, hi)
            if len(vals) < study.min_seeds:
                ci += "; n < min_seeds"
        else:
            mean, ci = "no finished seed", "-"
        reached = "-" if not steps else (f"{min(steps):,}" if min(steps) == max(steps)
                                         else f"{min(steps):,}-{max(steps):,}")
        rows.append([f"`{c.cell.name}`", mean, ci, f"{len(vals)}/{len(study.seeds)}", reached, partial])
    return rows


def _provenance(cells: Sequence[CellResult]) -> list[str]:
    commits: dict[str, set[str]] = {}
    hw: set[str] = set()
    for c in cells:
        for s in c.seeds:
            for p in s.config.get("study", {}).get("processes", []):
                key = f"{p.get('commit')}" + (" (dirty tree)" if p.get("dirty") else "")
                commits.setdefault(key, set()).add(c.cell.name)
                h = p.get("hardware", {})
                hw.add(f"{h.get('jax_platform', '?')} ({h.get('jax_device_kind', '?')}), "
                       f"{h.get('cpu_count', '?')} CPUs, {h.get('platform', '?')}")
    lines = [f"* commit `{k}`: {len(v)} cell(s)" for k, v in sorted(commits.items())]
    lines += [f"* hardware: {h}" for h in sorted(hw)]
    return lines or ["* no provenance recorded"]


def write_report(study: Study, results: str | Path, out: str | Path) -> Path:
    """Build ``report.md`` and its PNGs in ``out`` from ``results`` (``results/NAME``) alone."""
    results, out = Path(results), Path(out)
    if not results.is_dir():
        raise SystemExit(f"error: no results folder {results} (experiments.study run writes it)")
    out.mkdir(parents=True, exist_ok=True)
    cells = {c.name: load_cell(results, c) for c in study.cells}
    by_task: dict[str, list[CellResult]] = {}
    for c in study.cells:
        by_task.setdefault(c.task, []).append(cells[c.name])
    k = study.final_evals
    md = [f"# Study `{study.name}`", ""]
    if study.description:
        md += [study.description, ""]
    md += [f"Made by `python -m experiments.study report {results} --out {out}` from the files under "
           f"`{results}` and the study file. Seeds requested: {', '.join(map(str, study.seeds))} "
           f"(verdicts need {study.min_seeds} finished seeds per cell).", "",
           "Provenance of the results:", "",
           *_provenance(list(cells.values())), "",
           "## Final performance", "",
           ("The final value of a seed is its last evaluation (`final_evals` = 1)" if k == 1 else
            f"The final value of a seed is the mean of its last {k} evaluations (`final_evals`)")
           + "; the table gives "
           f"the mean over the finished seeds and its 95% percentile-bootstrap interval over seeds "
           f"({N_BOOT:,} resamples, RNG seed {BOOT_SEED}). Partial seeds (no summary.json) are listed "
           f"with the steps they reached and left out of the mean.", ""]
    figures: list[str] = []
    for task, cs in by_task.items():
        metric = primary_metric(cs)
        metrics = [metric] + (["return"] if metric == "success" else [])
        for m in metrics:
            md += [f"### {task}: {m}", "",
                   *_table(["cell", f"final {m} (mean)", "95% CI", "n finished", "steps reached",
                            "partial seeds"], final_rows(cs, m, study)), ""]
        safe = task.replace("/", "_")
        for m in metrics + ["misalignment"]:
            src, col, _ = METRICS[m]
            ylabel = {"success": "evaluation success rate", "return": "evaluation return",
                      "misalignment": "misalignment (metrics.jsonl)"}[m]
            p = plot_task(task, cs, src, col, ylabel, out / f"{safe}-{m}.png")
            figures += [f"### {task}: {ylabel}", "",
                        f"![{task} {m}]({p.name})" if p else f"No {m} rows logged yet.", ""]
    md += ["## Curves", "", "Mean over the seeds that logged each step; the band is a 95% percentile "
           f"bootstrap interval over those seeds ({N_BOOT_CURVE:,} resamples per step).", "", *figures]
    cres = [evaluate_claim(c, cells, study) for c in study.claims]
    md += ["## Claims", ""]
    if cres:
        md += [*_table(["paper's claim", "measured", "reproduced?"],
                       [[_claim_text(r.claim), r.measured, f"**{r.verdict}**"] for r in cres]), ""]
    else:
        md += ["The study file states no claims.", ""]
    rows = seed_rows([cells[c.name] for c in study.cells], study.seeds)
    summary = cell_summary(rows, study.seeds)
    write_csv(out / "results.csv", rows, COLUMNS)
    if summary:
        write_csv(out / "summary.csv", summary, list(summary[0]))
    md += ["### Verdict rules", "", RULES, *tables_md(rows, summary), "## Cells", "",
           *_table(["cell", "label", "task", "method", "agent term", "lam", "segment", "steps", "finished",
                    "partial"],
                   [[f"`{c.name}`", c.label, c.task, str(c.fields.get("method", "")),
                     str(c.fields.get("agent_term", "-")), str(c.fields.get("lam", "preset")),
                     str(c.fields.get("segment", "auto")), f"{c.fields['steps']:,}" if "steps" in c.fields
                     else "preset", str(len(cells[c.name].finished)) if cells[c.name].seeds else "not run",
                     str(len(cells[c.name].partial))] for c in study.cells]), ""]
    path = out / "report.md"
    path.write_text("\n".join(md))
    return path
