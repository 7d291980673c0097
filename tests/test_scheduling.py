"""The scheduling policy survives the AV1 encoder: episodes written as root must not leave the process real-time."""

import os

import numpy as np
from test_dataset_writer import z1_frame

from lerobot_egox.dataset_writer import EgoXDatasetWriter
from lerobot_egox.scheduling import keep_scheduling_policy


def test_the_policy_changed_inside_is_restored():
    before = os.sched_getscheduler(0)
    with keep_scheduling_policy():
        os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))  # allowed without privileges
        assert os.sched_getscheduler(0) == os.SCHED_BATCH
    assert os.sched_getscheduler(0) == before


def test_writing_an_episode_video_keeps_the_scheduling_policy(tmp_path):
    """Red as root without the guard (SVT-AV1 leaves the encoding thread SCHED_FIFO); as a regular user the encoder
    cannot change the policy and this passes either way."""
    before = (os.sched_getscheduler(0), os.sched_getparam(0))
    with EgoXDatasetWriter(tmp_path / "z1", image_size=(32, 32), source="test") as writer:
        for _ in range(3):
            writer.add_frame(**z1_frame(image=np.full((32, 32, 3), 90, dtype=np.uint8)))
        writer.save_episode()
    assert (os.sched_getscheduler(0), os.sched_getparam(0)) == before
