"""VLM-score baseline labeller: the model rates each image 0..1 against the goal.

Each image is one query (cached per image, so an image shared by several pairs is paid for
once). The pair's label comes from the two scores: a higher score for a -> 0, for b -> 1;
equal scores, or a score that could not be read, -> -1.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from varp_jax.labelling.base import NO_PREFERENCE, QueryPair
from varp_jax.labelling.parsing import parse_score
from varp_jax.labelling.prompts import fill, load_prompt
from varp_jax.labelling.vlm_base import _VLMLabellerBase
from varp_jax.labelling.vlm_client import VLMConfig


def scores_to_label(score_a: float | None, score_b: float | None) -> float:
    """0 if a scored higher, 1 if b did, -1 on a tie or a missing score."""
    if score_a is None or score_b is None or score_a == score_b:
        return NO_PREFERENCE
    return 0.0 if score_a > score_b else 1.0


class VLMScoreLabeller(_VLMLabellerBase):
    """Per-image VLM score labeller (``needs_images`` = ``mode``)."""

    kind = "score"

    def __init__(self, mode: str, task: str, cfg: VLMConfig, run_dir: str | Path, **goal_kw: object) -> None:
        super().__init__(mode, task, cfg, run_dir, **goal_kw)  # type: ignore[arg-type]
        note = load_prompt("score_sketch_note") if mode == "sketch" else ""
        self._score_t = fill(load_prompt("score"), sketch_note=note.rstrip("\n"))
        self._reask_t = load_prompt("score_reask")

    def _prompt_texts(self) -> list[str]:
        return [self._score_t, self._reask_t, f"max_tokens={self.cfg.max_tokens_score}"]

    def _query(self, key: str, image: np.ndarray) -> dict:
        """Score one image; the record's ``score`` is ``None`` if the reply stayed unreadable."""
        rec = self._new_record(key, [image])
        content = [{"type": "text", "text": fill(self._score_t, goal=self.goal)},
                   *self._image_parts([image], ["Image"])]
        replies, score = self._ask_parsed([{"role": "user", "content": content}],
                                          self.cfg.max_tokens_score, parse_score, rec)
        rec.update(score_replies=replies, score=score, parse_failed=score is None)
        return rec

    def label(self, pairs: Sequence[QueryPair]) -> np.ndarray:
        """Labels ``[N]`` in {0, 1, -1} from per-image scores."""
        pair_keys: list[tuple[str, str]] = []
        found: dict[str, dict | None] = {}
        jobs: dict[str, Callable[[], dict | None]] = {}
        for p in pairs:
            if p.image_a is None or p.image_b is None:
                raise ValueError(f"{self.name} needs image_a and image_b ({self.mode} images) on every pair")
            ks = []
            for img in (p.image_a, p.image_b):
                key = self._key([img], {})
                ks.append(key)
                if key in found or key in jobs:
                    continue
                if (rec := self._lookup(key)) is not None:
                    found[key] = rec
                else:
                    jobs[key] = lambda k=key, im=img: self._query(k, im)
            pair_keys.append((ks[0], ks[1]))
        found.update(self._run_jobs(jobs))
        score = lambda k: (found.get(k) or {}).get("score")
        labels = np.array([scores_to_label(score(ka), score(kb)) for ka, kb in pair_keys],
                          dtype=np.float64).reshape(len(pairs))
        return self._finish(labels)
