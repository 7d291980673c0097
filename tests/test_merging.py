import json

import pytest

from lerobot_egox import layout
from lerobot_egox.merging import merge_datasets
from lerobot_egox.scripts.merge import main as merge_main
from lerobot_egox.synthetic import write_synthetic_dataset
from lerobot_egox.validation import validate_dataset


def test_merge_keeps_egox_meta_and_validates(tmp_path):
    a = write_synthetic_dataset(tmp_path / "a", embodiments=("z1",), episodes=1, frames=10, seed=1)
    b = write_synthetic_dataset(tmp_path / "b", embodiments=("locoman", "z1"), episodes=1, frames=12, seed=2)
    assert merge_main(["--roots", str(a), str(b), "--out", str(tmp_path / "m")]) == 0
    meta = json.loads((tmp_path / "m" / layout.EGOX_META_FILE).read_text())
    assert meta["episodes"] == {"z1": {"episodes": 2, "frames": 22}, "locoman": {"episodes": 1, "frames": 12}}
    assert sorted(meta["embodiments"]) == ["locoman", "z1"] and len(meta["sources"]) == 2
    assert validate_dataset(tmp_path / "m") == []


def test_merge_refuses_mixed_image_sizes_and_leaves_nothing(tmp_path):
    a = write_synthetic_dataset(tmp_path / "a", episodes=1, frames=5, image_size=(32, 32))
    b = write_synthetic_dataset(tmp_path / "b", episodes=1, frames=5, image_size=(48, 48))
    with pytest.raises(Exception, match=r"image|shape|features"):
        merge_datasets([a, b], tmp_path / "m")
    assert not (tmp_path / "m").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b"]
