"""The stock lerobot-train, recording in every process what tests/policies/test_distributed_training.py checks.

    accelerate launch --multi_gpu --num_processes 2 tests/policies/distributed_probe.py RECORD_DIR <lerobot-train flags>

MXT+'s own methods run unchanged; after each training step (``MXTPlusPolicy.update``, which lerobot-train calls on
the unwrapped policy after the optimizer step) this process's ``RECORD_DIR/rank<r>.pt`` is rewritten with the
steps so far, the batches' global frame indices with the per-chunk-step action masks the policy gathered for them
(``_target_valid``) and the state of its EMA teachers.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import torch

from lerobot_egox.policies.modeling_mxt_plus import MXTPlusPolicy


def main() -> None:
    record = Path(sys.argv.pop(1))
    rank = int(os.environ.get("RANK", "0"))
    log: dict = {"steps": 0, "index": [], "action_is_pad": [], "target_valid": [], "teachers": None}
    target_valid, update = MXTPlusPolicy._target_valid, MXTPlusPolicy.update

    def recording_target_valid(self: MXTPlusPolicy, batch: dict) -> torch.Tensor:
        valid = target_valid(self, batch)
        if self.training:
            log["index"].append(batch["index"].detach().cpu().reshape(-1))
            log["action_is_pad"].append(batch["action_is_pad"].detach().cpu())
            log["target_valid"].append(valid.detach().cpu())
        return valid

    def recording_update(self: MXTPlusPolicy) -> None:
        update(self)
        log["steps"] += 1
        log["teachers"] = {key: value.detach().cpu().clone() for key, value in self.teachers.state_dict().items()}
        torch.save(log, record / f"rank{rank}.pt")

    MXTPlusPolicy._target_valid = recording_target_valid
    MXTPlusPolicy.update = recording_update
    from lerobot.scripts.lerobot_train import main as lerobot_train

    lerobot_train()


if __name__ == "__main__":
    main()
