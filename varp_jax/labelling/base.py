"""The labeller protocol shared by scripted teachers and VLM labellers.

Label convention (used everywhere in varp_jax, as in B-Pref / RL-VLM-F):

* ``y = 0``   -> the first segment (``a``, "image 1") is preferred;
* ``y = 1``   -> the second segment (``b``, "image 2") is preferred;
* ``y = 0.5`` -> equally preferable (B-Pref's "equal" teacher); trained on with target 0.5;
* ``y = -1``  -> no preference / cannot tell; such pairs are discarded and never stored.

So ``y`` is the index of the preferred segment and the Bradley-Terry target for
``sigmoid(R_b - R_a)``. The paper's Eq. (L_VLM) writes ``y_paper = 1`` for "a preferred",
i.e. ``y_paper = 1 - y``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

NO_PREFERENCE = -1.0
EQUAL = 0.5


@dataclass
class QueryPair:
    """What a labeller may look at for one pair of segments.

    Scripted teachers use the true rewards; VLM labellers use the images. Fields a labeller
    does not need may be ``None``.

    Attributes:
        task: task name (e.g. ``"soccer"``), selects the goal text for VLM prompts.
        true_rewards_a: ``[T_a]`` true per-step rewards of segment a (metrics/scripted teachers only).
        true_rewards_b: ``[T_b]`` same for segment b.
        image_a: ``[H, W, 3]`` uint8 image shown for segment a (sketched or plain final frame).
        image_b: ``[H, W, 3]`` uint8 image shown for segment b.
        success_a: whether episode a ended in success (metrics only), if known.
        success_b: same for b.
    """

    task: str
    true_rewards_a: np.ndarray | None = None
    true_rewards_b: np.ndarray | None = None
    image_a: np.ndarray | None = None
    image_b: np.ndarray | None = None
    success_a: bool | None = None
    success_b: bool | None = None
    meta: dict = field(default_factory=dict)

    @property
    def true_return_a(self) -> float:
        return float(np.sum(self.true_rewards_a)) if self.true_rewards_a is not None else float("nan")

    @property
    def true_return_b(self) -> float:
        return float(np.sum(self.true_rewards_b)) if self.true_rewards_b is not None else float("nan")


@runtime_checkable
class Labeller(Protocol):
    """Anything with a ``name``, a ``needs_images`` flag and ``label(pairs) -> labels``.

    ``label`` returns a float array ``[N]`` with values in {0, 1, 0.5, -1} (see module docstring).
    ``needs_images`` tells the pipeline whether it must render (and which: ``"sketch"`` or
    ``"final"``) -- ``None`` for labellers that only read true rewards.
    """

    name: str
    needs_images: str | None

    def label(self, pairs: Sequence[QueryPair]) -> np.ndarray: ...
