"""VLM preference labeller (two-stage RL-VLM-F protocol, as adopted by VARP) and the factory.

Stage 1 (analysis) shows image 1 (segment a) and image 2 (segment b) with the task's goal and
asks for a description of each and a comparison against the goal; stage 2 (labelling) sends
that analysis back and asks for one number: 0 = image 1 better, 1 = image 2 better, -1 = no
difference / cannot tell. With ``mode="sketch"`` (VARP) the images are final frames with the
trajectory sketch drawn on them and the prompt explains the sketch; with ``mode="final"``
(RL-VLM-F) they are plain final frames.

Every paid query is appended to ``<run_dir>/labels.jsonl`` (and to the shared cache, if
configured) before its label is used, so reruns and resumed runs never pay twice.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from varp_jax.labelling.base import NO_PREFERENCE, QueryPair
from varp_jax.labelling.parsing import parse_label, vlm_to_label
from varp_jax.labelling.prompts import fill, load_prompt
from varp_jax.labelling.vlm_base import _VLMLabellerBase
from varp_jax.labelling.vlm_client import VLMConfig
from varp_jax.labelling.vlm_score import VLMScoreLabeller


class VLMPreferenceLabeller(_VLMLabellerBase):
    """Two-stage VLM preference labeller (``needs_images`` = ``mode``)."""

    kind = "preference"

    def __init__(self, mode: str, task: str, cfg: VLMConfig, run_dir: str | Path, **goal_kw: object) -> None:
        super().__init__(mode, task, cfg, run_dir, **goal_kw)  # type: ignore[arg-type]
        self._analysis_t = load_prompt(f"preference_analysis_{mode}")
        self._label_t = load_prompt("preference_label")
        self._reask_t = load_prompt("preference_reask")

    def _prompt_texts(self) -> list[str]:
        return [self._analysis_t, self._label_t, self._reask_t,
                f"label_stage_images={self.cfg.label_stage_images}",
                f"max_tokens={self.cfg.max_tokens_analysis},{self.cfg.max_tokens_label}"]

    def _query(self, key: str, img1: np.ndarray, img2: np.ndarray, order: str) -> dict:
        """Both stages for (image 1, image 2); returns the record (``label`` in the VLM's order)."""
        images = self._image_parts([img1, img2], ["Image 1", "Image 2"])
        rec = self._new_record(key, [img1, img2], order=order)
        prompt1 = fill(self._analysis_t, goal=self.goal)
        r1 = self.client.chat([{"role": "user", "content": [{"type": "text", "text": prompt1}, *images]}],
                              self.cfg.max_tokens_analysis)
        self._account(r1, rec)
        rec["analysis"] = r1.text
        prompt2 = fill(self._label_t, goal=self.goal, analysis=r1.text)
        content2: list[dict] = [{"type": "text", "text": prompt2}]
        if self.cfg.label_stage_images:
            content2 += images
        replies, label = self._ask_parsed([{"role": "user", "content": content2}],
                                          self.cfg.max_tokens_label, parse_label, rec)
        rec.update(label_replies=replies, label=-1 if label is None else label, parse_failed=label is None)
        return rec

    def label(self, pairs: Sequence[QueryPair]) -> np.ndarray:
        """Labels ``[N]`` in {0, 1, -1} for the pairs (cached answers first, then new queries)."""
        orders = ("ab", "ba") if self.cfg.swap_check else ("ab",)
        keys: list[dict[str, str]] = []
        found: dict[str, dict | None] = {}
        jobs: dict[str, Callable[[], dict | None]] = {}
        for p in pairs:
            if p.image_a is None or p.image_b is None:
                raise ValueError(f"{self.name} needs image_a and image_b ({self.mode} images) on every pair")
            per = {}
            for order in orders:
                i1, i2 = (p.image_a, p.image_b) if order == "ab" else (p.image_b, p.image_a)
                key = self._key([i1, i2], {})
                per[order] = key
                if key in found or key in jobs:
                    continue
                if (rec := self._lookup(key)) is not None:
                    found[key] = rec
                else:
                    jobs[key] = lambda k=key, a=i1, b=i2, o=order: self._query(k, a, b, o)
            keys.append(per)
        found.update(self._run_jobs(jobs))
        labels = np.full(len(pairs), NO_PREFERENCE, dtype=np.float64)
        for i, per in enumerate(keys):
            got = [vlm_to_label((found.get(k) or {}).get("label"), swapped=(o == "ba"))
                   for o, k in per.items()]
            if len(set(got)) == 1:
                labels[i] = got[0]
            else:
                self._stats.inc("swap_inconsistent")
        return self._finish(labels)


def make_vlm_labeller(kind: str, mode: str, task: str, cfg: VLMConfig | None = None,
                      run_dir: str | Path = ".", goal: str | None = None,
                      goal_file: str | Path | None = None) -> _VLMLabellerBase:
    """Build a VLM labeller.

    Args:
        kind: ``"preference"`` (two-stage pairwise query) or ``"score"`` (per-image 0..1 score).
        mode: ``"sketch"`` (VARP: final frame + trajectory sketch) or ``"final"`` (plain final frame).
        task: task name (``"soccer"`` or ``"soccer-v3"``), selects ``prompts/goals/<task>.txt``.
        cfg: client, cache and budget settings (defaults: gpt-4o on the OpenAI API).
        run_dir: the run directory; the label store is ``<run_dir>/labels.jsonl``.
        goal: custom goal text (instead of the task's goal file).
        goal_file: path to a custom goal text file.

    Raises:
        VLMKeyError: the API-key environment variable is not set.
        UnknownTaskError: no goal file for ``task`` and no custom goal.
    """
    cfg = cfg or VLMConfig()
    if kind == "preference":
        return VLMPreferenceLabeller(mode, task, cfg, run_dir, goal=goal, goal_file=goal_file)
    if kind == "score":
        return VLMScoreLabeller(mode, task, cfg, run_dir, goal=goal, goal_file=goal_file)
    raise ValueError(f"kind must be 'preference' or 'score', got {kind!r}")
