"""The check that ``--policy.human_hand_tokenizer`` names the robot hand the data's human joints were retargeted to."""

from __future__ import annotations

import logging

import pytest

from lerobot_egox.policies.human_hand import check_human_hand, retargeted_hands

DATA = ("human", "xarm7")  # the embodiments of the retargeted fixture


def test_the_retargeted_hand_is_read_from_the_merged_datasets_sources(retargeted_human_xarm7_dataset, human_z1_dataset):
    assert retargeted_hands(retargeted_human_xarm7_dataset) == {"xarm7"}
    assert retargeted_hands(human_z1_dataset) == set()


def test_unread_retargeted_joints_are_warned_about_and_a_matching_option_passes(retargeted_human_xarm7_dataset, caplog):
    with caplog.at_level(logging.WARNING):
        check_human_hand(retargeted_human_xarm7_dataset, None, DATA)
    assert "--policy.human_hand_tokenizer=xarm7" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        check_human_hand(retargeted_human_xarm7_dataset, "xarm7", DATA)
    assert not caplog.text


def test_an_option_the_data_does_not_support_names_the_file(retargeted_human_xarm7_dataset, human_z1_dataset):
    with pytest.raises(ValueError, match=r"retargeted to \[.xarm7.\] .*meta/egox\.json"):
        check_human_hand(retargeted_human_xarm7_dataset, "g1", DATA)
    with pytest.raises(ValueError, match=r"no source in .*meta/egox\.json records retarget_hand"):
        check_human_hand(human_z1_dataset, "g1", ("human", "z1"))
    with pytest.raises(ValueError, match="has no xarm7 episodes"):
        check_human_hand(retargeted_human_xarm7_dataset, "xarm7", ("human",))


def test_a_dataset_without_its_record_is_said_to_lack_it(retargeted_human_xarm7_dataset, tmp_path):
    import shutil

    copy = shutil.copytree(retargeted_human_xarm7_dataset / "meta", tmp_path / "copy" / "meta")
    (copy / "egox.json").unlink()
    with pytest.raises(ValueError, match=r"meta/egox\.json is missing"):
        check_human_hand(copy.parent, "xarm7", DATA)
