"""Are MXT+'s dreaming targets informative? Their spread and the dreaming loss against a constant and a copy.

Trains MXT+ on an EgoX dataset (the training step of lerobot-train: forward, backward, clip, optimizer step,
``policy.update()``) and prints, at step 0 and at checkpoints: the mean pairwise cosine of the teacher's raw
latents and of the centred targets over one batch (1 = all targets the same vector), the action and dreaming
losses, the dreaming loss over that of the best constant prediction of the batch's targets (below 1: the
dreams carry information about the sample; 1 or more: a constant would do as well), and over that of copying the
present, the teacher's centred latent of the current frame predicted for every offset (below 1: the dreams
predict where the scene goes, not only where it is).

    .venv/bin/python benchmarks/bench_dreaming.py --root data/xarm7_sort --steps 300
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")


def _batches(policy, root: Path, repo_id: str, batch_size: int):
    import torch
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_egox import layout

    meta = LeRobotDatasetMetadata(repo_id, root=root)
    pre, _ = make_pre_post_processors(policy.config, dataset_stats=meta.stats)
    dataset = LeRobotDataset(
        repo_id, root=root, delta_timestamps=resolve_delta_timestamps(policy.config, meta), return_uint8=True
    )
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=batch_size, shuffle=True, drop_last=True, generator=torch.Generator().manual_seed(0)
    )
    while True:
        for batch in loader:
            batch[layout.IMAGE_KEY] = batch[layout.IMAGE_KEY].float() / 255.0
            yield pre(batch)


def _raw_latent_cosine(policy, batch) -> float:
    """Mean pairwise cosine of the teacher's uncentred latents at the unpadded offsets of one batch."""
    from lerobot_egox.policies.modeling_mxt_plus import _mean_pairwise_cosine

    (name, rows), *_ = policy._groups(batch)
    centered = policy._dream_targets(name, batch, rows)
    latents = centered + policy.dream_centers[name].mean
    return float(_mean_pairwise_cosine(latents[~policy._dream_pad(batch, rows)]))


def present_only(batch: dict) -> dict:
    """The batch with every loaded observation frame replaced by the current one (padding flags kept)."""
    return {
        key: value[:, :1].expand_as(value) if key.startswith("observation.") and not key.endswith("_is_pad") else value
        for key, value in batch.items()
    }


def copy_loss(policy, batch) -> float:
    """The dreaming loss of predicting, at every offset, the teacher's centred latent of the current frame (the
    targets of a batch whose future frames are all the present one), reduced as ``forward`` reduces the dreaming
    loss: Eq. 6 averaged over each sample's unpadded offsets, then over the samples that have one, weighted by
    their embodiment's weight. For the latent targets (``dream_target=latent``, the default)."""
    present = present_only(batch)
    total = weights = 0.0
    for name, rows in policy._groups(batch):
        valid = (~policy._dream_pad(batch, rows)).float()
        copied = policy._dream_targets(name, present, rows)
        per_offset = policy._latent_loss(copied, policy._dream_targets(name, batch, rows))
        per_sample = (per_offset * valid).sum(1) / valid.sum(1).clamp_min(1.0)
        weight = policy.embodiment_weight(name)
        has_offset = valid.sum(1) > 0
        total += float(weight * per_sample[has_offset].sum())
        weights += weight * float(has_offset.sum())
    return total / max(weights, 1e-12)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, required=True, help="an EgoX dataset (one embodiment)")
    parser.add_argument("--repo-id", default="local/bench_dreaming")
    parser.add_argument("--preset", default="small")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--every", type=int, default=50, help="report every this many steps")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--json", type=Path, help="also write the rows here")
    args = parser.parse_args()

    import torch
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy, make_policy_config

    import lerobot_egox  # noqa: F401  (registers mxt_plus)

    torch.manual_seed(0)
    meta = LeRobotDatasetMetadata(args.repo_id, root=args.root)
    config = make_policy_config("mxt_plus", device="cpu", push_to_hub=False, preset=args.preset)
    policy = make_policy(config, ds_meta=meta)
    optimizer_preset = policy.config.get_optimizer_preset()
    optimizer = optimizer_preset.build(policy.get_optim_params())
    stream = _batches(policy, args.root, args.repo_id, args.batch_size)
    probe = next(stream)

    rows = []
    print(
        f"{'step':>5} {'raw cos':>8} {'target cos':>10} {'action':>8} {'dream':>8} {'dream/const':>11} "
        f"{'dream/copy':>10}"
    )
    for step in itertools.count():
        if step % args.every == 0 or step == args.steps:
            policy.eval()
            with torch.no_grad():
                _, info = policy.forward(probe)
                copied = copy_loss(policy, probe)
            row = {"step": step, "raw_latent_cos": _raw_latent_cosine(policy, probe), **info, "copy_loss": copied}
            row["dream_vs_copy"] = info["dream_loss"] / max(copied, 1e-12)
            rows.append(row)
            print(
                f"{step:>5} {row['raw_latent_cos']:>8.3f} {info['dream_target_cos']:>10.3f} "
                f"{info['action_loss']:>8.4f} {info['dream_loss']:>8.4f} {info['dream_vs_constant']:>11.3f} "
                f"{row['dream_vs_copy']:>10.3f}"
            )
        if step == args.steps:
            break
        policy.train()
        loss, _ = policy.forward(next(stream))
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), optimizer_preset.grad_clip_norm)
        optimizer.step()
        policy.update()
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
