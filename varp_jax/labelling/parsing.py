"""Robust parsing of VLM replies: preference labels (-1/0/1) and scores in [0, 1].

Models do not always answer with the bare number the prompt asks for. The parsers accept the
common variants ("**1**", "Label: 0", ``{"label": 1}``, "Image 2 is better, so 1", a reasoning
paragraph ending in "Final answer: -1", ...) and prefer an *explicit* final answer over any
number that merely occurs in the reasoning ("image 1", "image 2", "1. ..." enumerations).
Anything they cannot read confidently gives ``None``; the caller re-asks or records -1.
"""

from __future__ import annotations

import json
import re

VALID_LABELS = (-1, 0, 1)


def vlm_to_label(raw: int | None, swapped: bool = False) -> float:
    """Map the VLM's answer (0 = image 1, 1 = image 2, -1 / None = none) to our label for (a, b).

    Our convention (``base.py``): 0 = segment a preferred, 1 = b preferred, -1 = discard. Image 1
    shows a and image 2 shows b, unless ``swapped`` (the order-swap check's second query).
    """
    if raw not in (0, 1):
        return -1.0
    return float(1 - raw) if swapped else float(raw)

_NUM = r"(-\s?1|\+?0|\+?1)(?!\w|\.\d)"
# "label: 0", "final answer is 1", "preference = -1", "my answer would be: 0"
_EXPLICIT = re.compile(
    r"\b(?:final\s+answer|final\s+label|answer|label|preference|output|result|verdict|choice)"
    r"(?:\s+(?:is|would\s+be|will\s+be|should\s+be))?\s*(?:[:=]|-(?=\s))?\s*(?:is\s+)?[\"'(\[]*" + _NUM,
    re.IGNORECASE,
)
# "so 1", "therefore, the answer is 0", "hence -1", "thus: 1"
_CONCLUSION = re.compile(
    r"\b(?:so|therefore|thus|hence|consequently)\b[,:]?\s*(?:the\s+\w+\s+is\s+|it\s+is\s+|i\s+choose\s+)?"
    r"[\"'(\[]*" + _NUM,
    re.IGNORECASE,
)
_IMAGE_REF = re.compile(
    r"\b(?:image|img|picture|frame|segment|option|trajectory)\s*#?\s*[12]\b", re.IGNORECASE
)
_ENUM = re.compile(r"^\s*[0-9]\s*[.)]\s+(?=\S)", re.MULTILINE)
_BARE = re.compile(r"(?<![\w.\-/])" + _NUM)
_JSON_OBJ = re.compile(r"\{[^{}]*\}", re.DOTALL)
_LABEL_KEYS = ("label", "preference", "answer", "final_answer", "choice", "result")
_SCORE_KEYS = ("score", "rating", "value", "progress")


def _clean(text: str) -> str:
    """Remove markdown emphasis, code fences and heading marks; normalise unicode minus signs."""
    text = text.replace("\u2212", "-").replace("\u2013", "-")
    text = re.sub(r"```[a-zA-Z]*", " ", text)
    text = text.replace("**", "").replace("__", "").replace("`", "")
    text = re.sub(r"^\s*#+\s*", "", text, flags=re.MULTILINE)
    return text.strip()


def _to_label(token: str) -> int | None:
    try:
        value = int(token.replace(" ", "").lstrip("+"))
    except ValueError:
        return None
    return value if value in VALID_LABELS else None


def _json_values(text: str, keys: tuple[str, ...]) -> list[object]:
    """Values of the given keys in every JSON object embedded in ``text`` (in order)."""
    out: list[object] = []
    for m in _JSON_OBJ.finditer(text):
        try:
            obj = json.loads(m.group(0))
        except json.JSONDecodeError:
            continue
        if isinstance(obj, dict):
            lowered = {str(k).lower(): v for k, v in obj.items()}
            out.extend(lowered[k] for k in keys if k in lowered)
    return out


def parse_label(text: str | None) -> int | None:
    """Read a preference label (-1, 0 or 1) from a free-text reply; ``None`` if unreadable.

    Order of precedence: a JSON object with a ``label``-like key; the last explicit answer
    ("label: 0", "final answer is 1"); the last conclusion ("..., so 1"); a reply that is just
    the number; finally the last non-empty line, if, after removing "image 1/2" references
    and list enumerations, it contains exactly one candidate number.
    """
    if not text:
        return None
    raw = text.replace("\u2212", "-")
    for value in reversed(_json_values(raw, _LABEL_KEYS)):
        if isinstance(value, bool):
            continue
        if isinstance(value, int | float) and float(value) in VALID_LABELS:
            return int(value)
        if isinstance(value, str) and (lab := _to_label(value.strip())) is not None:
            return lab
    clean = _clean(text)
    for pattern in (_EXPLICIT, _CONCLUSION):
        matches = list(pattern.finditer(clean))
        if matches:
            lab = _to_label(matches[-1].group(1))
            if lab is not None:
                return lab
    stripped = clean.strip(" \t\n.!\"'()[]")
    if (lab := _to_label(stripped)) is not None and re.fullmatch(r"[-+]?\s?[01]", stripped):
        return lab
    lines = [ln for ln in clean.splitlines() if ln.strip()]
    if not lines:
        return None
    last = _ENUM.sub(" ", _IMAGE_REF.sub(" ", lines[-1]))
    found = {_to_label(m.group(1)) for m in _BARE.finditer(last)}
    found.discard(None)
    if len(found) == 1:
        return found.pop()
    return None


_SCORE_EXPLICIT = re.compile(
    r"\b(?:score|rating|progress)\b(?:\s+(?:is|of|would\s+be))?\s*[:=]?\s*"
    r"(\d+(?:\.\d+)?|\.\d+)\s*(/\s*(?:10|100|1)\b|%)?",
    re.IGNORECASE,
)
_SCORE_BARE = re.compile(r"(?<![\w.])(\d+(?:\.\d+)?|\.\d+)\s*(/\s*(?:10|100|1)\b|%)?(?![\w.]|\.\d)")


def _scale(number: str, suffix: str | None) -> float | None:
    value = float(number)
    if suffix:
        suffix = suffix.replace(" ", "")
        value = value / 100.0 if suffix in ("%", "/100") else value / float(suffix[1:])
    return value if 0.0 <= value <= 1.0 else None


def parse_score(text: str | None) -> float | None:
    """Read a success score in [0, 1] from a free-text reply; ``None`` if unreadable/out of range.

    Accepts JSON (``{"score": 0.7}``), "Score: 0.7", "score of 7/10", "70%", or a reply that is
    just a number. The last explicit "score" wins; a bare number only counts if the last line
    holds exactly one.
    """
    if not text:
        return None
    for value in reversed(_json_values(text, _SCORE_KEYS)):
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value) if 0.0 <= float(value) <= 1.0 else None
        if isinstance(value, str):
            return parse_score(value)
    clean = _clean(text)
    matches = list(_SCORE_EXPLICIT.finditer(clean))
    if matches:
        return _scale(matches[-1].group(1), matches[-1].group(2))
    lines = [ln for ln in clean.splitlines() if ln.strip()]
    if not lines:
        return None
    last = _ENUM.sub(" ", _IMAGE_REF.sub(" ", lines[-1]))
    found = list(_SCORE_BARE.finditer(last))
    if len(found) == 1:
        return _scale(found[0].group(1), found[0].group(2))
    return None
