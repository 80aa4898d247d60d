"""The config dataclasses refuse an unknown choice when constructed (``varp_jax/choices.py``), with
the message the command line gives for the same typo."""

from __future__ import annotations

import dataclasses
import re
import typing

import pytest
import tyro

from varp_jax.choices import check_choices, choices
from varp_jax.config import RunConfig
from varp_jax.preferences import FeedbackConfig
from varp_jax.reward_model import AGENT_TERMS, RewardConfig

pytestmark = pytest.mark.unit


@dataclasses.dataclass(frozen=True)
class Opt:
    kind: typing.Literal["a", "b"] | None = None


def _cli_message(args: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    with pytest.raises(SystemExit):
        tyro.cli(RunConfig, args=args)
    out = capsys.readouterr()
    text = re.sub(r"[\s│╭╮╰╯─]+", " ", out.out + out.err)  # the box and its line breaks
    return text


@pytest.mark.parametrize("field, typo", [("agent_term", "relatve"), ("method", "pebbel"),
                                         ("segment", "episodes"), ("backend", "gpu")])
def test_run_config_refuses_what_the_command_line_refuses(field: str, typo: str,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(ValueError) as e:
        RunConfig(**{field: typo})
    msg, flag = str(e.value), "--" + field.replace("_", "-")
    assert msg.startswith(f"invalid choice {typo!r} for argument '{flag}'. Expected one of")
    assert msg.rstrip(".") in _cli_message([flag, typo], capsys)


def test_reward_and_feedback_configs_refuse_unknown_choices() -> None:
    # the case: at lam 0 the form is never used, so the typo would pass silently
    with pytest.raises(ValueError, match=r"invalid choice 'relatve' for RewardConfig\.agent_term\. "
                                         r"Expected one of \('paper', 'penalise', 'relative'\)\."):
        RewardConfig(lam=0.0, agent_term="relatve")
    with pytest.raises(ValueError, match="for FeedbackConfig.selection"):
        FeedbackConfig(selection="entropyy")
    with pytest.raises(ValueError, match="for FeedbackConfig.segment_kind"):
        FeedbackConfig(segment_kind="episodes")
    with pytest.raises(ValueError, match="agent_term"):  # dataclasses.replace constructs too
        dataclasses.replace(RewardConfig(), agent_term="Paper")
    for form in AGENT_TERMS:
        assert RewardConfig(agent_term=form).agent_term == form
    assert FeedbackConfig(selection="entropy", segment_kind="episode").selection == "entropy"


def test_every_literal_field_is_checked_and_none_only_where_allowed() -> None:
    assert set(choices(RunConfig)) >= {"method", "labeller", "agent_term", "segment", "selection", "scale",
                                       "backend", "reward_dtype", "mjx_eval"}
    assert choices(RewardConfig) == {"agent_term": AGENT_TERMS, "init": ("lecun", "orthogonal", "torch")}
    assert set(choices(FeedbackConfig)) == {"segment_kind", "selection"}

    check_choices(Opt())
    check_choices(Opt("b"))
    with pytest.raises(ValueError, match=r"invalid choice 'c' for Opt\.kind\. Expected one of \('a', 'b'\) "
                                         r"\(or None\)\."):
        check_choices(Opt("c"))
    with pytest.raises(ValueError, match="invalid choice 1"):  # 1 == True, but not a choice of a str field
        check_choices(Opt(1))
