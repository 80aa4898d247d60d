"""What a training run asks of its labeller around the VLM's endpoint: the client settings a run's
flags give (:func:`vlm_config`), the start-up check of a run (:func:`preflight_run`, through
:func:`varp_jax.labelling.vlm_client.preflight`: one cheap request before any work, so a wrong URL,
key or model fails in seconds, not after hours of training on nothing),
the lines a run prints about its labeller first (:func:`labeller_lines`), and during the run the
failed feedback sessions (:func:`session_failed`) and the stop (:func:`outage`).

The rule for ``--labeller auto``: it always picks the scripted teacher, whatever keys the
environment holds; only ``--labeller vlm`` queries a VLM (and spends money on a paid API).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from varp_jax.labelling.vlm_client import (  # noqa: F401  (the start-up check lives with the client)
    PREFLIGHT_CONNECT_S,
    PREFLIGHT_READ_S,
    VLMConfig,
    VLMPreflightError,
    preflight,
)


def vlm_config(run: Any) -> VLMConfig:
    """The :class:`VLMConfig` a :class:`~varp_jax.config.RunConfig`'s flags give."""
    return VLMConfig(model=run.vlm_model, base_url=run.vlm_base_url, api_key_env=run.api_key_env,
                     max_cost_usd=run.max_cost_usd, max_queries=run.max_queries,
                     max_retries=run.vlm_max_retries, max_consecutive_failures=run.vlm_max_failures,
                     progress=run.progress)


def preflight_labeller(labeller: Any) -> str | None:
    """:func:`preflight` of a user's labeller object when it is a VLM labeller (it has a
    :class:`VLMConfig` as ``cfg``); ``None`` for any other labeller."""
    cfg = getattr(labeller, "cfg", None)
    return preflight(cfg) if isinstance(cfg, VLMConfig) else None


def labeller_lines(r: Any) -> list[str]:
    """The lines a run prints first about its labeller (``r``: a resolved run): who labels, and for a
    VLM the spend cap and the stop after failures; for the scripted teacher of a VLM method, how to
    switch to the VLM (``--labeller auto`` never picks it)."""
    run = r.run
    if r.labeller == "vlm":
        cap = "no spend cap" if run.max_cost_usd is None else f"spend capped at ${run.max_cost_usd:g}"
        stop = (f"stops after {run.vlm_max_failures} queries in a row fail" if run.vlm_max_failures
                else "never stops for failed queries")
        what = "images with sketches" if r.images == "sketch" else "final frames"
        return [f"labeller: VLM {run.vlm_model} at {run.vlm_base_url or 'the OpenAI API'} ({what}); {cap} "
                f"(--max-cost-usd), {stop} (--vlm-max-failures)"]
    if r.labeller == "none":
        return ["labeller: none (SAC on the true reward)"]
    lines = [f"labeller: scripted teacher '{r.labeller}' (ground-truth preferences, no API calls)"]
    if run.method in ("varp", "rlvlmf", "vlm-score"):
        cap = "" if run.max_cost_usd is None else f", spend capped at ${run.max_cost_usd:g} by --max-cost-usd"
        lines.append(f"  (to query a VLM instead: pass --labeller vlm, with the key in ${run.api_key_env} "
                     f"[--vlm-model {run.vlm_model} --vlm-base-url URL]{cap}; --labeller auto never does)")
    return lines


def failures(labeller: Any) -> int:
    """Queries of ``labeller`` so far that gave no usable answer (failed after all retries, skipped
    after its stop, unreadable replies); 0 for labellers without VLM stats."""
    stats = getattr(labeller, "stats", None)
    if not callable(stats):
        return 0
    st = stats()
    return int(st.get("failed_queries", 0) + st.get("outage_skipped", 0) + st.get("parse_failures", 0))


def session_failed(labeller: Any, labels: np.ndarray, failures_before: int) -> bool:
    """Whether a feedback session's labelling failed as a whole: not one label came back (all -1)
    and some of its queries failed (:func:`failures` grew since ``failures_before``). Such a session
    is not counted as a feedback session (its queries are asked again at the next one)."""
    return bool(np.all(np.asarray(labels) < 0)) and failures(labeller) > failures_before


def outage(labeller: Any) -> str | None:
    """Why ``labeller`` stopped asking (its ``outage``: too many failed queries in a row, or a refused
    key or model), else ``None``."""
    why = getattr(labeller, "outage", None)
    return None if why is None else str(why)


def preflight_run(r: Any, labeller: Any = None) -> str | None:
    """The start-up check of a resolved run ``r`` (:func:`preflight`) when a VLM labels it: the one its
    flags name, or a user's VLM labeller object; ``None`` (nothing checked) for other labellers."""
    if labeller is not None:  # a labeller object has its own client settings
        return preflight_labeller(labeller)
    if r.labeller != "vlm":
        return None
    cfg = vlm_config(r.run)
    return preflight(cfg)
