"""Which robot hand a training dataset's human ``ee_joints`` were retargeted to, checked against
``--policy.human_hand_tokenizer``.

``egox-convert`` and ``egox-collect`` with ``--retarget_hand`` write a human episode's fingertips retargeted to a
robot hand's joints into its ``ee_joints`` and record the robot in the source's settings in ``meta/egox.json``
(``retarget_hand``), which ``egox-merge`` keeps. MXT+ reads those joints with that robot's ``ee_joints`` tokenizer
when ``human_hand_tokenizer`` names it; this module makes sure the option and the data agree.
"""

from __future__ import annotations

import logging
from pathlib import Path

from lerobot_egox.egox_meta import recorded_sources

logger = logging.getLogger(__name__)


def retargeted_hands(root: str | Path) -> set[str]:
    """The robot hands the human ``ee_joints`` of the dataset at ``root`` were retargeted to, from its sources."""
    hands = set()
    for source in recorded_sources(root):
        settings = source.get("settings") if isinstance(source, dict) else None
        hand = settings.get("retarget_hand") if isinstance(settings, dict) else None
        if hand is not None:
            hands.add(str(hand))
    return hands


def check_human_hand(root: str | Path, human_hand_tokenizer: str | None) -> None:
    """Raise where ``human_hand_tokenizer`` cannot read the dataset's human hand joints as asked: the data has none,
    or they were retargeted to another hand (or to several). Without the option, warn that retargeted joints go
    unread."""
    hands = retargeted_hands(root)
    option = "--policy.human_hand_tokenizer"
    where = f"{Path(root) / 'meta/egox.json'} (its sources' retarget_hand)"
    if human_hand_tokenizer is None:
        if hands:
            logger.warning(
                "the human ee_joints of %s are retargeted to %s, which the policy does not read; pass %s=%s to read "
                "them with that robot's ee_joints tokenizer",
                where,
                sorted(hands),
                option,
                sorted(hands)[0],
            )
        return
    if not hands:
        raise ValueError(
            f"{option}={human_hand_tokenizer} reads the human's retargeted hand joints, but no source of {where} "
            "retargeted any: convert or collect the human data with --retarget_hand, or drop the option"
        )
    if hands != {human_hand_tokenizer}:
        raise ValueError(
            f"{option}={human_hand_tokenizer}, but the human ee_joints of {where} are retargeted to {sorted(hands)}: "
            "one policy reads one robot hand's joints; retarget every human source to that hand"
        )
