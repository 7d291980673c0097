"""Command lines of the stock LeRobot CLIs (``lerobot-train``, ``lerobot-eval``) and the EgoX ones, and running them.

``egox-demo`` and ``egox-experiment`` chain these tools as subprocesses; both build their command lines here so
that a training or an evaluation is always launched the same way.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
from collections.abc import Mapping, Sequence
from pathlib import Path

LOG_TAIL_LINES = 30
# The fastest lerobot-train settings on a 2-core CPU (docs/mxt_plus.md, "Workers and threads"): 2 DataLoader
# workers; MXT+/MXT on 1 torch thread (their workers decode three video frames per sample), stock ACT, bound by
# its ResNet18 and reading one frame, on 2 (1.0 s per step at batch 32 against 1.3 s on 1, measured 2026-12-16).
CPU_NUM_WORKERS = 2
CPU_TORCH_THREADS: dict[str, int] = {"mxt_plus": 1, "mxt": 1, "act": 2}


def cpu_train_env(policy_type: str) -> dict[str, str]:
    """Environment variables of a CPU ``lerobot-train`` run of ``policy_type``: its fastest torch thread count."""
    threads = CPU_TORCH_THREADS.get(policy_type)
    return {} if threads is None else {"OMP_NUM_THREADS": str(threads)}


def _run_to_the_end(command: Sequence[str], **popen_options) -> int:
    """Run ``command`` and return its exit status; the child is killed when this process leaves early.

    A Python SIGTERM handler that raises (``egox-experiment``'s, which ends the run) must not fire between the fork
    and the point where the child is guarded by the kill below: ``subprocess.run`` only kills a child once ``Popen``
    has returned, so a SIGTERM while the child is forked and exec'd would leave it running. The handler is held back
    (a SIGTERM only recorded) until the guard is in place, then put back and run for every SIGTERM held; also when
    ``Popen`` fails.
    """
    held: list[int] = []
    handler = signal.getsignal(signal.SIGTERM)
    hold = callable(handler) and threading.current_thread() is threading.main_thread()

    def release() -> None:
        if hold:
            signal.signal(signal.SIGTERM, handler)
            for signum in held:
                handler(signum, None)

    if hold:
        signal.signal(signal.SIGTERM, lambda signum, frame: held.append(signum))
    try:
        process = subprocess.Popen(command, **popen_options)
    except BaseException:
        release()
        raise
    with process:
        try:
            release()
            return process.wait()
        except BaseException:
            process.kill()
            raise


class CommandError(RuntimeError):
    """A subprocess exited with a non-zero status; the message names the command, its log and the log's tail."""


def console_script(name: str) -> str:
    """The path of console script ``name`` (``lerobot-train``, ``egox-collect``, ...) of the running interpreter."""
    return str(Path(sys.executable).parent / name)


def lerobot_train_command(
    dataset_root: str | Path,
    output_dir: str | Path,
    policy_args: Sequence[str],
    steps: int,
    batch_size: int,
    *,
    repo_id: str | None = None,
    device: str = "cpu",
    num_workers: int = 1,
    save_freq: int | None = None,
    log_freq: int = 50,
    seed: int | None = None,
) -> list[str]:
    """``lerobot-train`` on a local EgoX dataset, nothing pushed to the hub, no wandb.

    ``policy_args`` chooses the policy: ``--policy.type=...`` (from scratch) or ``--policy.path=...`` (finetune),
    plus any ``--policy.<field>=...`` overrides. ``repo_id`` defaults to ``local/<dataset folder name>``.
    """
    command = [
        console_script("lerobot-train"),
        f"--dataset.repo_id={repo_id or 'local/' + Path(dataset_root).name}",
        f"--dataset.root={dataset_root}",
        *policy_args,
        "--policy.push_to_hub=false",
        f"--policy.device={device}",
        f"--steps={steps}",
        f"--batch_size={batch_size}",
        f"--num_workers={num_workers}",
        f"--save_freq={save_freq or steps}",
        f"--log_freq={log_freq}",
        "--wandb.enable=false",
        f"--output_dir={output_dir}",
    ]
    if seed is not None:
        command.append(f"--seed={seed}")
    return command


def lerobot_resume_command(output_dir: str | Path) -> list[str]:
    """``lerobot-train`` continuing an interrupted run from its last checkpoint under ``output_dir``."""
    config = Path(output_dir) / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    return [console_script("lerobot-train"), "--resume=true", f"--config_path={config}"]


def lerobot_eval_command(
    policy_path: str | Path,
    output_dir: str | Path,
    embodiment: str,
    task: str,
    *,
    variant: str = "id",
    n_episodes: int = 2,
    batch_size: int = 1,
    device: str = "cpu",
    image_size: tuple[int, int] | None = None,
    episode_length: int = 0,
    seed: int | None = None,
) -> list[str]:
    """``lerobot-eval`` of a checkpoint in the EgoX MuJoCo env; episode ``i`` is reset with seed ``seed + i``."""
    command = [
        console_script("lerobot-eval"),
        f"--policy.path={policy_path}",
        f"--policy.device={device}",
        "--env.type=egox",
        f"--env.embodiment={embodiment}",
        f"--env.task={task}",
        f"--env.variant={variant}",
        f"--eval.n_episodes={n_episodes}",
        f"--eval.batch_size={batch_size}",
        f"--output_dir={output_dir}",
    ]
    if image_size is not None:
        command.append(f"--env.image_size=[{image_size[0]},{image_size[1]}]")
    if episode_length:
        command.append(f"--env.episode_length={episode_length}")
    if seed is not None:
        command.append(f"--seed={seed}")
    return command


def run_command(
    command: Sequence[str],
    *,
    log: Path | None = None,
    cwd: Path | None = None,
    env: Mapping[str, str] | None = None,
    pass_fds: Sequence[int] = (),
) -> None:
    """Run ``command``; its output goes to the terminal, or to ``log`` (appended) when given. ``env`` adds to (or
    overrides) this process's environment variables; ``pass_fds`` are file descriptors the command inherits.

    Raises :class:`CommandError` on a non-zero exit, with the last lines of the log when there is one.
    """
    environment = None if env is None else os.environ | dict(env)
    if log is None:
        print("\n$ " + " ".join(command), flush=True)
        status = _run_to_the_end(command, cwd=cwd, env=environment, pass_fds=pass_fds)
    else:
        log.parent.mkdir(parents=True, exist_ok=True)
        with log.open("a") as stream:
            stream.write("$ " + " ".join(command) + "\n")
            stream.flush()
            status = _run_to_the_end(
                command, cwd=cwd, env=environment, stdout=stream, stderr=subprocess.STDOUT, pass_fds=pass_fds
            )
    if status != 0:
        message = f"{Path(command[0]).name} exited with status {status}"
        if log is not None:
            tail = "\n".join(log.read_text(errors="replace").splitlines()[-LOG_TAIL_LINES:])
            message += f"; its output is in {log}, ending:\n{tail}"
        raise CommandError(message)
