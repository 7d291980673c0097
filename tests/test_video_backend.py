import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).parents[1]
TORCHCODEC_ERROR_PAGE = "libtorchcodec"  # a word of the ~110-line page LeRobot logs when torchcodec cannot load


def run_python(code: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)


def torchcodec_loads() -> bool:
    return run_python("import torchcodec").returncode == 0


def test_lerobot_reads_videos_without_the_torchcodec_error_page_and_keeps_a_working_torchcodec(
    two_embodiment_dataset,
):
    probe = run_python(
        "import logging; logging.basicConfig(level=logging.INFO)\n"
        "import lerobot_egox\n"
        "from lerobot.datasets.lerobot_dataset import LeRobotDataset\n"
        f"dataset = LeRobotDataset('local/d', root={str(two_embodiment_dataset)!r})\n"
        "frame = dataset[len(dataset) - 1]\n"
        "print(dataset._video_backend, tuple(frame['observation.images.main'].shape))\n"
    )
    assert probe.returncode == 0, probe.stderr
    backend, shape = probe.stdout.split(maxsplit=1)
    assert shape.strip() == "(3, 32, 32)"
    if torchcodec_loads():
        assert backend == "torchcodec"
    else:
        assert backend == "pyav"
        assert TORCHCODEC_ERROR_PAGE not in probe.stderr and "falling back to 'pyav'" not in probe.stderr


def test_datasets_imported_first_still_writes_and_reads(tmp_path):
    """``datasets`` imported before this package (as in a script that imports LeRobot first) must not try to import
    the torchcodec that was marked absent, which it does when it casts the rows it writes."""
    probe = run_python(
        "from lerobot.datasets.lerobot_dataset import LeRobotDataset\n"
        "import lerobot_egox\n"
        "from lerobot_egox.synthetic import write_synthetic_dataset\n"
        f"root = write_synthetic_dataset({str(tmp_path / 'd')!r}, embodiments=('xarm7',), episodes=1, frames=4)\n"
        "dataset = LeRobotDataset('local/d', root=root)\n"
        "print(len(dataset), tuple(dataset[0]['observation.images.main'].shape))\n"
    )
    assert probe.returncode == 0, probe.stderr[-3000:]
    assert probe.stdout.split("\n")[-2] == "4 (3, 32, 32)"
