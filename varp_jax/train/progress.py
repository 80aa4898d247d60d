"""The progress bar of a run and its one-line summary of the latest metrics row."""

from __future__ import annotations

from typing import Any


def progress_bar(total: int, start: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=start, disable=not enabled, unit="step", unit_scale=True,
                dynamic_ncols=True, mininterval=2.0)


def postfix(row: dict[str, Any]) -> str:
    parts = [f"ret {row['episode_return']:.1f}" if "episode_return" in row else "",
             f"succ {row['success']:.2f}" if "success" in row else "",
             f"labels {row['labels_used']}" if "labels_used" in row else "",
             f"${row['vlm_cost_usd']:.2f}" if "vlm_cost_usd" in row else ""]
    return " ".join(p for p in parts if p)
