"""Preference accuracy of a labeller, binned by the pairs' true-return gap (the paper's question
"Does representing trajectories with sketches improve the accuracy of VLM-based preferences?").

1. Collect episodes of a spread of quality. MetaWorld: the scripted expert with Gaussian action
   noise at several levels, plus uniformly random actions. DMC (no trained policy here): random
   actions and open-loop sine gaits of several amplitudes. Per episode we keep the true rewards,
   success, the final frame and the sketched frame (same camera). The episodes are cached in
   ``OUT/episodes_<task>_<hash>.npz``; a run with the same collection settings (any mode or
   labeller) reuses them, so ``--mode sketch`` and ``--mode final`` label the same pairs.
2. Form ``--pairs`` seeded pairs of distinct episodes and label them (VLM: sketched frames for
   ``--mode sketch``, plain final frames for ``--mode final``; scripted teachers: true rewards).
   The VLM's run directory is ``OUT``, so ``OUT/labels.jsonl`` caches every answer.
3. Report accuracy against the true-return preference per |return gap| bin, the fraction of
   "no preference" (-1) answers and the cost: a table on stdout, ``OUT/pref_accuracy_<mode>.json``
   and the bar plot ``OUT/pref_accuracy.png`` (sketch and final side by side when both exist).
   Scripted teachers and the VLM-score baseline append their name to both files
   (``pref_accuracy_sketch_oracle.json``, ``pref_accuracy_oracle.png``).

    python -m experiments.pref_accuracy --task soccer --labeller oracle --pairs 200
    OPENAI_API_KEY=... python -m experiments.pref_accuracy --task soccer --labeller vlm --mode sketch
    OPENAI_API_KEY=... python -m experiments.pref_accuracy --task soccer --labeller vlm --mode final
"""

from __future__ import annotations

import varp_jax.envs  # noqa: F401  # isort: skip  (chooses MUJOCO_GL before mujoco is imported)
import hashlib
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import tyro

from varp_jax.envs import CameraSpec, Env, canonical_name, family, make_env
from varp_jax.labelling.base import EQUAL, NO_PREFERENCE, QueryPair
from varp_jax.labelling.scripted import make_teacher
from varp_jax.labelling.vlm import make_vlm_labeller
from varp_jax.labelling.vlm_client import VLMConfig, VLMKeyError
from varp_jax.metrics import accuracy_by_gap, preference_accuracy
from varp_jax.sketch import SketchStyle, sketch_episode

LabellerName = Literal["scripted", "oracle", "stochastic", "mistake", "skip", "equal", "myopic", "vlm"]
MODES = ("sketch", "final")
EPISODE_CACHE_VERSION = 1
MODE_LEGEND = {"sketch": "final frame + sketch (VARP)", "final": "final frame only (RL-VLM-F)"}


@dataclass
class PrefAccuracyConfig:
    """Which task and labeller, how many episodes and pairs, how to bin, where to write."""

    task: str = "soccer"
    """Task name (drawer-open, soccer, sweep-into, walker, cheetah, or any registry name)."""
    labeller: LabellerName = "vlm"
    """vlm, or a scripted B-Pref teacher on true rewards (scripted = oracle); teachers need no key."""
    mode: Literal["sketch", "final"] = "sketch"
    """Images shown to the VLM: sketched final frames (VARP) or plain final frames (RL-VLM-F)."""
    kind: Literal["preference", "score"] = "preference"
    """VLM query: two-stage pairwise preference, or per-image 0..1 score (baseline)."""
    pairs: int = 200
    """Number of pairs of distinct episodes to label (at most episodes * (episodes - 1) / 2)."""
    episodes: int = 40
    """Number of episodes to collect (spread round-robin over the behaviour policies)."""
    steps: int = 0
    """Steps per episode; 0: the task's full episode (500 MetaWorld, 1000 DMC)."""
    seed: int = 0
    """Episode k is reset with seed + k; pairs and teacher noise are seeded from it too."""
    bins: tuple[float, ...] = ()
    """Explicit |return gap| bin edges (K + 1 values); empty: ``n_bins`` quantile bins."""
    n_bins: int = 4
    """Number of quantile bins of the |return gap| when ``bins`` is empty."""
    out: Path | None = None
    """Output directory; default runs/pref_accuracy/<task>."""
    size: int = 224
    """Render size (width = height) of the final and sketched frames."""
    camera: str = ""
    """A model camera name (e.g. corner, topview) instead of the task's default camera."""
    noise_levels: tuple[float, ...] = (0.0, 0.3, 0.6, 1.0)
    """MetaWorld: standard deviations of the Gaussian noise added to the expert's actions."""
    random_policy: bool = True
    """Include a uniformly random policy among the behaviour policies."""
    sine_amplitudes: tuple[float, ...] = (0.2, 0.5, 0.8, 1.0)
    """DMC: amplitudes of the open-loop sine gaits (one policy each; actions are in [-1, 1])."""
    sine_period: int = 40
    """DMC sine gaits: period in control steps."""
    vlm_model: str = "gpt-4o"
    """VLM model name sent to the server."""
    vlm_base_url: str | None = None
    """Chat-completions server URL (e.g. http://localhost:8000/v1); None: OpenAI."""
    api_key_env: str = "OPENAI_API_KEY"
    """Name of the environment variable holding the API key (local servers: any non-empty value)."""
    max_cost_usd: float | None = None
    """Stop paying for new VLM queries once the spend in OUT/labels.jsonl reaches this (rest -> -1)."""
    max_queries: int | None = None
    """Stop after this many paid VLM queries in OUT/labels.jsonl (rest -> -1); None: no cap."""
    vlm_concurrency: int = 4
    """VLM queries in flight at once."""
    vlm_image_size: int | None = 224
    """Resize images sent to the VLM so the longer side has this many pixels; None: as rendered."""
    image_detail: str = "auto"
    """OpenAI image detail (low / high / auto)."""
    swap_check: bool = False
    """Ask each pair in both orders and keep only consistent answers (else -1); costs twice."""
    progress: bool = True
    """Show progress bars."""
    plot: bool = True
    """Write the bar plot PNG."""

    def out_dir(self) -> Path:
        return self.out if self.out is not None else Path("runs/pref_accuracy") / self.task


# ---------------------------------------------------------------------------------------------
# Episodes
# ---------------------------------------------------------------------------------------------
@dataclass
class Episodes:
    """The collected episodes (arrays over episodes ``N``; rewards padded to ``T_max`` by zeros)."""

    policy: np.ndarray  # [N] str
    seeds: np.ndarray  # [N] int
    rewards: np.ndarray  # [N, T_max] float64
    lengths: np.ndarray  # [N] int
    success: np.ndarray  # [N] int8: 1 / 0, -1 = the task has no success signal
    final: np.ndarray  # [N, H, W, 3] uint8 plain final frames
    sketch: np.ndarray  # [N, H, W, 3] uint8 sketched final frames

    @property
    def returns(self) -> np.ndarray:
        return self.rewards.sum(axis=1)

    def __len__(self) -> int:
        return len(self.policy)

    def episode_rewards(self, i: int) -> np.ndarray:
        return self.rewards[i, : self.lengths[i]]


def behaviour_policies(cfg: PrefAccuracyConfig) -> list[str]:
    """Policy names, e.g. ``expert0.3`` / ``random`` (MetaWorld) or ``sine0.5`` / ``random`` (DMC)."""
    if family(cfg.task) == "metaworld":
        names = [f"expert{n:g}" for n in cfg.noise_levels]
    else:
        names = [f"sine{a:g}" for a in cfg.sine_amplitudes]
    if cfg.random_policy:
        names.append("random")
    if not names:
        raise ValueError("no behaviour policy: give noise levels / sine amplitudes or keep --random-policy")
    return names


def rollout(env: Env, policy: str, seed: int, steps: int, sine_period: int,
            style: SketchStyle) -> dict[str, Any]:
    """One episode of ``policy``: true rewards, success, final frame and sketched final frame."""
    rng = np.random.default_rng(seed)
    obs = env.reset(seed=seed)
    phase = rng.uniform(0, 2 * np.pi, env.act_dim)
    track, rewards, success = [env.track_point()], [], False
    for t in range(steps or env.max_episode_steps):
        if policy == "random":
            act = rng.uniform(-1, 1, env.act_dim)
        elif policy.startswith("expert"):
            expert = env.expert_action(obs)
            if expert is None:
                raise ValueError(f"task {env.name} has no scripted expert")
            act = expert + float(policy[len("expert"):]) * rng.standard_normal(env.act_dim)
        elif policy.startswith("sine"):
            act = float(policy[len("sine"):]) * np.sin(2 * np.pi * t / sine_period + phase)
        else:
            raise ValueError(f"unknown policy {policy!r}")
        obs, r, term, trunc, info = env.step(np.clip(act, -1, 1))
        rewards.append(r)
        track.append(env.track_point())
        success = success or bool(info.get("success", 0.0))
        if term or trunc:
            break
    frame = env.render()
    sketched = sketch_episode(frame, np.asarray(track), env.camera(), style)  # the frame's own camera
    return {"rewards": np.asarray(rewards, np.float64), "success": success, "final": frame,
            "sketch": sketched}


def episode_cache_path(cfg: PrefAccuracyConfig) -> Path:
    """``OUT/episodes_<task>_<hash>.npz``; the hash covers every setting that changes the episodes."""
    key = {"v": EPISODE_CACHE_VERSION, "task": canonical_name(cfg.task), "episodes": cfg.episodes,
           "steps": cfg.steps, "seed": cfg.seed, "size": cfg.size, "camera": cfg.camera,
           "policies": behaviour_policies(cfg), "sine_period": cfg.sine_period}
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:12]
    return cfg.out_dir() / f"episodes_{cfg.task}_{digest}.npz"


def collect_episodes(cfg: PrefAccuracyConfig) -> Episodes:
    """Roll out ``cfg.episodes`` episodes (episode ``k``: policy ``k mod P``, seed ``seed + k``)."""
    policies = behaviour_policies(cfg)
    spec = CameraSpec(kind="fixed", name=cfg.camera) if cfg.camera else None
    env = make_env(cfg.task, width=cfg.size, height=cfg.size, camera=spec)
    style = SketchStyle()
    eps: list[dict[str, Any]] = []
    names, seeds = [], []
    t0 = time.perf_counter()
    try:
        for k in range(cfg.episodes):
            pol = policies[k % len(policies)]
            eps.append(rollout(env, pol, cfg.seed + k, cfg.steps, cfg.sine_period, style))
            names.append(pol)
            seeds.append(cfg.seed + k)
            if cfg.progress:
                print(f"\rcollecting episodes {k + 1}/{cfg.episodes}", end="", file=sys.stderr, flush=True)
        has_success = env.has_success
    finally:
        env.close()
    if cfg.progress:
        print(f" ({time.perf_counter() - t0:.1f} s)", file=sys.stderr)
    t_max = max(len(e["rewards"]) for e in eps)
    rewards = np.zeros((len(eps), t_max))
    for i, e in enumerate(eps):
        rewards[i, : len(e["rewards"])] = e["rewards"]
    return Episodes(
        policy=np.asarray(names, dtype=str), seeds=np.asarray(seeds, np.int64), rewards=rewards,
        lengths=np.asarray([len(e["rewards"]) for e in eps], np.int64),
        success=np.asarray([int(e["success"]) if has_success else -1 for e in eps], np.int8),
        final=np.stack([e["final"] for e in eps]), sketch=np.stack([e["sketch"] for e in eps]))


def save_episodes(eps: Episodes, path: Path) -> None:
    """Write atomically (a temporary file renamed into place)."""
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        np.savez_compressed(f, **asdict(eps))
    os.replace(tmp, path)


def load_episodes(path: Path) -> Episodes:
    with np.load(path, allow_pickle=False) as z:
        return Episodes(**{k: z[k] for k in Episodes.__dataclass_fields__})


def get_episodes(cfg: PrefAccuracyConfig) -> tuple[Episodes, Path, bool]:
    """The cached episodes if ``OUT`` has them for these settings, else collect and cache them.
    Returns ``(episodes, cache path, reused)``."""
    path = episode_cache_path(cfg)
    if path.exists():
        return load_episodes(path), path, True
    eps = collect_episodes(cfg)
    save_episodes(eps, path)
    return eps, path, False


# ---------------------------------------------------------------------------------------------
# Pairs, labels, metrics
# ---------------------------------------------------------------------------------------------
def sample_pairs(n_episodes: int, n_pairs: int, seed: int) -> np.ndarray:
    """``[n_pairs, 2]`` episode indices: distinct unordered pairs without repeats, random order."""
    total = n_episodes * (n_episodes - 1) // 2
    if n_pairs > total:
        raise ValueError(f"{n_pairs} pairs asked but {n_episodes} episodes give only {total} distinct "
                         f"pairs: raise --episodes or lower --pairs")
    rng = np.random.default_rng([seed, 7919])
    i, j = np.triu_indices(n_episodes, k=1)
    pick = rng.choice(total, size=n_pairs, replace=False)
    ab = np.stack([i[pick], j[pick]], axis=1)
    swap = rng.random(n_pairs) < 0.5
    ab[swap] = ab[swap][:, ::-1]
    return ab


def build_queries(task: str, eps: Episodes, ab: np.ndarray, mode: str) -> list[QueryPair]:
    images = eps.sketch if mode == "sketch" else eps.final

    def succ(i: int) -> bool | None:
        return None if eps.success[i] < 0 else bool(eps.success[i])

    return [QueryPair(task, true_rewards_a=eps.episode_rewards(a), true_rewards_b=eps.episode_rewards(b),
                      image_a=images[a], image_b=images[b], success_a=succ(a), success_b=succ(b),
                      meta={"episodes": (int(a), int(b))}) for a, b in ab]


def gap_edges(gaps: np.ndarray, bins: tuple[float, ...], n_bins: int) -> np.ndarray:
    """Explicit edges (sorted), or ``n_bins`` quantile bins of ``gaps`` (duplicate edges merged)."""
    if bins:
        edges = np.sort(np.asarray(bins, np.float64))
        if len(edges) < 2:
            raise ValueError("--bins needs at least two edges")
        return edges
    if n_bins < 1:
        raise ValueError("--n-bins must be >= 1")
    edges = np.unique(np.quantile(gaps, np.linspace(0, 1, n_bins + 1)))
    return edges if len(edges) >= 2 else np.array([edges[0], edges[0]])


def _nan_to_none(x: Any) -> Any:
    if isinstance(x, float) and math.isnan(x):
        return None
    if isinstance(x, list):
        return [_nan_to_none(v) for v in x]
    return x


def make_labeller(cfg: PrefAccuracyConfig, out: Path) -> Any:
    if cfg.labeller != "vlm":
        kind = "oracle" if cfg.labeller == "scripted" else cfg.labeller
        return make_teacher(kind, seed=cfg.seed)
    vcfg = VLMConfig(model=cfg.vlm_model, base_url=cfg.vlm_base_url, api_key_env=cfg.api_key_env,
                     max_cost_usd=cfg.max_cost_usd, max_queries=cfg.max_queries,
                     concurrency=cfg.vlm_concurrency, image_size=cfg.vlm_image_size,
                     image_detail=cfg.image_detail, swap_check=cfg.swap_check, progress=cfg.progress)
    return make_vlm_labeller(cfg.kind, cfg.mode, cfg.task, vcfg, run_dir=out)


def result_stem(cfg: PrefAccuracyConfig, mode: str | None = None) -> str:
    """``pref_accuracy_<mode>`` for the VLM preference labeller, else with the labeller appended
    (``pref_accuracy_sketch_oracle``, ``pref_accuracy_final_vlm-score``)."""
    mode = mode or cfg.mode
    return f"pref_accuracy_{mode}{_suffix(cfg)}"


def _suffix(cfg: PrefAccuracyConfig) -> str:
    if cfg.labeller == "vlm":
        return "" if cfg.kind == "preference" else "_vlm-score"
    return f"_{'oracle' if cfg.labeller == 'scripted' else cfg.labeller}"


def format_table(res: dict[str, Any]) -> str:
    def f(x: float | None, pct: bool = True) -> str:
        return "   -  " if x is None else (f"{100 * x:5.1f}%" if pct else f"{x:6.3g}")

    e = res["edges"]
    lines = [f"{res['task']}  {res['labeller']}  mode={res['mode']}  pairs={res['pairs']}  "
             f"episodes={res['n_episodes']}",
             f"{'bin':>3}  {'|return gap|':>23}  {'pairs':>5}  {'decided':>7}  {'accuracy':>8}  "
             f"{'no-pref':>7}"]
    for k in range(len(res["accuracy"])):
        lines.append(f"{k + 1:>3}  [{e[k]:10.4g}, {e[k + 1]:10.4g}]  {res['count'][k]:5d}  "
                     f"{res['decided'][k]:7d}  {f(res['accuracy'][k]):>8}  {f(res['no_pref_frac'][k]):>7}")
    lines.append(f"all  {'':23}  {res['pairs']:5d}  {res['overall_decided']:7d}  "
                 f"{f(res['overall_accuracy']):>8}  {f(res['overall_no_pref_frac']):>7}")
    if res["cost_usd"] is not None:
        lines.append(f"cost: ${res['cost_usd']:.4f} this run ({res['vlm_stats'].get('queries', 0):.0f} new "
                     f"queries, {res['vlm_stats'].get('cache_hits', 0):.0f} cached); "
                     f"${res['dir_cost_usd']:.4f} paid in total for OUT/labels.jsonl")
    return "\n".join(lines)


def evaluate(cfg: PrefAccuracyConfig, labels: np.ndarray, eps: Episodes, ab: np.ndarray) -> dict[str, Any]:
    """The metrics dict written to JSON (without the run bookkeeping)."""
    ret = eps.returns
    ra, rb = ret[ab[:, 0]], ret[ab[:, 1]]
    edges = gap_edges(np.abs(ra - rb), cfg.bins, cfg.n_bins)
    binned = accuracy_by_gap(labels, ra, rb, edges)
    decided = ((labels == 0) | (labels == 1)) & (ra != rb)
    return {
        "edges": edges.tolist(),
        "accuracy": _nan_to_none(binned["accuracy"].tolist()),
        "count": binned["count"].astype(int).tolist(),
        "decided": binned["decided"].astype(int).tolist(),
        "no_pref_frac": _nan_to_none(binned["no_pref_frac"].tolist()),
        "equal_frac": _nan_to_none(binned["equal_frac"].tolist()),
        "overall_accuracy": _nan_to_none(preference_accuracy(labels, ra, rb)),
        "overall_decided": int(decided.sum()),
        "overall_no_pref_frac": float(np.mean(labels == NO_PREFERENCE)),
        "overall_equal_frac": float(np.mean(labels == EQUAL)),
        "tied_pairs": int(np.sum(ra == rb)),
        "per_pair": {"a": ab[:, 0].tolist(), "b": ab[:, 1].tolist(), "return_a": ra.tolist(),
                     "return_b": rb.tolist(), "label": labels.tolist()},
    }


def policy_summary(eps: Episodes) -> dict[str, dict[str, float]]:
    out = {}
    for pol in dict.fromkeys(eps.policy.tolist()):
        m = eps.policy == pol
        s = eps.success[m]
        out[pol] = {"episodes": int(m.sum()), "mean_return": float(eps.returns[m].mean()),
                    "min_return": float(eps.returns[m].min()), "max_return": float(eps.returns[m].max()),
                    "success_rate": float(np.mean(s)) if (s >= 0).all() else None}
    return out


# ---------------------------------------------------------------------------------------------
# Plot
# ---------------------------------------------------------------------------------------------
def plot_results(out: Path, stem_suffix: str) -> tuple[Path, list[str]] | None:
    """Bar plot of accuracy per gap bin; one bar group per bin, one bar per mode with a result file
    (``pref_accuracy_<mode><suffix>.json``) in ``out``. Returns (png path, modes plotted)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    results = {}
    for mode in MODES:
        p = out / f"pref_accuracy_{mode}{stem_suffix}.json"
        if p.exists():
            results[mode] = json.loads(p.read_text())
    if not results:
        return None
    k = max(len(r["accuracy"]) for r in results.values())
    width = 0.8 / len(results)
    fig, ax = plt.subplots(figsize=(1.6 + 1.5 * k, 3.6))
    colors = {"sketch": "tab:orange", "final": "tab:blue"}
    for m, (mode, r) in enumerate(results.items()):
        acc = np.array([np.nan if a is None else a for a in r["accuracy"]])
        x = np.arange(len(acc)) + (m - (len(results) - 1) / 2) * width
        ax.bar(x, np.nan_to_num(acc), width, color=colors[mode],
               label=f"{MODE_LEGEND[mode]}: {100 * (r['overall_accuracy'] or 0):.0f}% overall")
        for xi, a, n, nopref in zip(x, acc, r["decided"], r["no_pref_frac"], strict=True):
            text = "n/a" if np.isnan(a) else f"{100 * a:.0f}%\nn={n}"
            if nopref:
                text += f"\n-1: {100 * nopref:.0f}%"
            ax.text(xi, (0 if np.isnan(a) else a) + 0.01, text, ha="center", va="bottom", fontsize=7)
    ref = next(iter(results.values()))
    same = all(np.allclose(r["edges"], ref["edges"]) for r in results.values())
    e = ref["edges"]
    ticks = [f"bin {i + 1}\n[{e[i]:.3g}, {e[i + 1]:.3g}]" if same else f"bin {i + 1}" for i in range(k)]
    ax.set_xticks(np.arange(k), ticks, fontsize=8)
    ax.set_ylim(0, 1.4)
    ax.set_yticks(np.linspace(0, 1, 6))
    ax.axhline(0.5, color="gray", lw=0.8, ls="--")
    ax.set_ylabel("preference accuracy")
    ax.set_xlabel("|true return gap| of the pair" + ("" if same else " (bin edges differ per mode)"))
    ax.set_title(f"{ref['task']}: {ref['labeller'].replace('-' + ref['mode'], '')}", fontsize=10)
    ax.legend(fontsize=7, loc="upper center", ncol=len(results), frameon=False)
    fig.tight_layout()
    png = out / f"pref_accuracy{stem_suffix}.png"
    fig.savefig(png, dpi=120)
    plt.close(fig)
    return png, list(results)


# ---------------------------------------------------------------------------------------------
# Main
# ---------------------------------------------------------------------------------------------
def main(cfg: PrefAccuracyConfig) -> dict[str, Any]:
    """Run the experiment; returns the result dict (also written to ``OUT/<stem>.json``)."""
    out = cfg.out_dir()
    out.mkdir(parents=True, exist_ok=True)
    labeller = make_labeller(cfg, out)  # a missing API key fails here, before any rollout
    try:
        eps, ep_path, reused = get_episodes(cfg)
        ab = sample_pairs(len(eps), cfg.pairs, cfg.seed)
        queries = build_queries(cfg.task, eps, ab, cfg.mode)
        t0 = time.perf_counter()
        labels = np.asarray(labeller.label(queries), np.float64)
        label_s = time.perf_counter() - t0
        stats = labeller.stats() if hasattr(labeller, "stats") else None
    finally:
        if hasattr(labeller, "close"):
            labeller.close()
    res: dict[str, Any] = {"task": cfg.task, "labeller": labeller.name, "mode": cfg.mode, "pairs": len(ab),
                           **evaluate(cfg, labels, eps, ab)}
    res.update(
        cost_usd=None if stats is None else float(stats["cost_usd"]),
        dir_cost_usd=None if stats is None else float(stats["run_cost_usd"]),
        vlm_stats={} if stats is None else {k: (v if isinstance(v, bool) else float(v))
                                            for k, v in stats.items()},
        label_seconds=label_s, n_episodes=len(eps), episodes_file=ep_path.name, episodes_reused=reused,
        policies=policy_summary(eps), seed=cfg.seed, steps=cfg.steps,
        config={k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()})
    json_path = out / f"{result_stem(cfg)}.json"
    tmp = json_path.with_name(json_path.name + ".tmp")
    tmp.write_text(json.dumps(res, indent=1))
    os.replace(tmp, json_path)
    print(format_table(res))
    print(f"wrote {json_path}" + (f" (episodes reused from {ep_path.name})" if reused else ""))
    if cfg.plot and (plotted := plot_results(out, _suffix(cfg))) is not None:
        res["plot"], res["plot_modes"] = str(plotted[0]), plotted[1]
        print(f"wrote {plotted[0]} ({' vs '.join(plotted[1])})")
    return res


if __name__ == "__main__":
    try:
        main(tyro.cli(PrefAccuracyConfig, description=__doc__))
    except VLMKeyError as e:
        sys.exit(f"error: {e}")
