"""Which robot hand a training dataset's human ``ee_joints`` were retargeted to, checked against
``--policy.human_hand_tokenizer``.

``egox-convert`` and ``egox-collect`` with ``--retarget_hand`` write a human episode's fingertips retargeted to a
robot hand's joints into its ``ee_joints`` and record the robot in the source's settings in ``meta/egox.json``
(``retarget_hand``), which ``egox-merge`` keeps. MXT+ reads those joints with that robot's ``ee_joints`` tokenizer,
normalised with that robot's statistics, when ``human_hand_tokenizer`` names it; this module makes sure the option
and the data agree.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from pathlib import Path

from lerobot_egox import layout
from lerobot_egox.egox_meta import UNRECORDED_SOURCE, recorded_sources

logger = logging.getLogger(__name__)
OPTION = "--policy.human_hand_tokenizer"


def retargeted_hands(root: str | Path) -> set[str]:
    """The robot hands the human ``ee_joints`` of the dataset at ``root`` were retargeted to, from its sources."""
    hands = set()
    for source in recorded_sources(root):
        settings = source.get("settings") if isinstance(source, dict) else None
        hand = settings.get("retarget_hand") if isinstance(settings, dict) else None
        if hand is not None:
            hands.add(str(hand))
    return hands


def check_human_hand(root: str | Path, human_hand_tokenizer: str | None, data_embodiments: Iterable[str]) -> None:
    """Raise where ``human_hand_tokenizer`` cannot read the human hand joints of the dataset at ``root`` (whose
    episodes are of ``data_embodiments``) as asked: no source retargeted any, they were retargeted to another hand
    (or to several), or the data has no episodes of that robot to normalise them with. Without the option, warn
    that retargeted joints go unread."""
    hands = retargeted_hands(root)
    meta = Path(root) / layout.EGOX_META_FILE
    if human_hand_tokenizer is None:
        if hands:
            logger.warning(
                "the human episodes of %s carry hand joints retargeted to %s (%s), which the policy does not read; "
                "pass %s=%s to read them with that robot's ee_joints tokenizer",
                root,
                sorted(hands),
                meta,
                OPTION,
                sorted(hands)[0],
            )
        return
    asked = f"{OPTION}={human_hand_tokenizer}"
    if not hands:
        unrecorded = recorded_sources(root) == [UNRECORDED_SOURCE]
        why = f"{meta} is missing or lists no source" if unrecorded else f"no source in {meta} records retarget_hand"
        raise ValueError(
            f"{asked} reads the human's retargeted hand joints, but {why}: convert or collect the human data with "
            "--retarget_hand (egox-merge keeps the record), or drop the option"
        )
    if hands != {human_hand_tokenizer}:
        raise ValueError(
            f"{asked}, but the human hand joints of {root} are retargeted to {sorted(hands)} (the retarget_hand of "
            f"the sources in {meta}): one policy reads one robot hand's joints; retarget every human source to it"
        )
    if human_hand_tokenizer not in set(data_embodiments):
        raise ValueError(
            f"{asked} normalises the human's hand joints with {human_hand_tokenizer}'s statistics, but {root} has no "
            f"{human_hand_tokenizer} episodes: add some to the training mixture (egox-merge)"
        )
