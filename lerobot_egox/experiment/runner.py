"""Running stages in a run folder: skip the done ones, resume interrupted trainings, show progress with an ETA.

A stage is done when ``<stage folder>/stage.json`` holds its key; that record is written only after the command
succeeded, with the fingerprint of the code that ran it (and of every earlier attempt a resumed training continued).
Each record has an id of that making (``made``) and the ids of its inputs' makings (``made_from``); a done stage is
stale when one of its inputs was made again since, or is gone, or is stale itself, and a stale stage is made again.
A train stage with a checkpoint of its current inputs continues with LeRobot's ``--resume=true``; any other
unfinished stage starts again from an empty folder (``egox-merge`` and ``lerobot-eval`` refuse an existing output).
A stage runs only once its inputs are done, and one process at a time runs the stages of a folder
(``run_folder_lock``).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import shutil
import signal
import sys
import threading
import time
import uuid
from collections.abc import Iterator, Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path

from tqdm import tqdm

from lerobot_egox.atomic_files import write_text_atomically
from lerobot_egox.commands import CommandError, lerobot_resume_command, run_command
from lerobot_egox.experiment.provenance import code_fingerprint, describe_fingerprint
from lerobot_egox.experiment.stages import CHECKPOINT, Stage

RECORD_NAME = "stage.json"
ATTEMPTS_NAME = "attempts.json"  # the code fingerprint of each run of a stage's command into its folder, in order
LOG_NAME = "log.txt"
LOCK_NAME = ".egox-experiment.lock"
DONE, STALE, RESUMABLE, PENDING = "done", "stale", "resumable", "pending"


class RunFolderBusy(RuntimeError):
    """Another process is running the stages of the same run folder."""


def _exit_on_sigterm(signum: int, frame: object) -> None:
    sys.exit(128 + signum)


# The open lock file of each run folder this process holds (resolved path -> descriptor), passed on to the stages'
# tools so that the lock lasts as long as the last of them.
_held_locks: dict[Path, int] = {}


@contextlib.contextmanager
def run_folder_lock(root: Path) -> Iterator[None]:
    """Hold an exclusive lock on ``root`` while its stages run: a second process would take a running training
    for an interrupted one, or empty the folder of a stage that is still running.

    While it is held, SIGTERM ends this process through Python's exit path (in the main thread), so the running
    stage's tool is killed (``commands.run_command`` kills its child on the way out) before the lock is released.
    Each stage's tool inherits the lock file (:func:`run_stage`), so a tool left running by a ``kill -9`` of this
    process keeps the folder locked until it ends."""
    root.mkdir(parents=True, exist_ok=True)
    with open(root / LOCK_NAME, "w") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RunFolderBusy(
                f"another egox-experiment, or a tool one started, is running in {root}; wait for it to end"
            ) from None
        in_main_thread = threading.current_thread() is threading.main_thread()
        previous = signal.signal(signal.SIGTERM, _exit_on_sigterm) if in_main_thread else None
        key = root.resolve()
        _held_locks[key] = handle.fileno()
        try:
            yield
        finally:
            del _held_locks[key]
            if in_main_thread:
                signal.signal(signal.SIGTERM, previous)
            # no LOCK_UN: it would release the lock for the tools that share it too; closing the file releases this
            # process's hold, and the lock ends with the last holder


def stage_record(stage: Stage, root: Path) -> dict | None:
    """The ``stage.json`` of a done stage, ``None`` when it is not done."""
    record = root / stage.directory / RECORD_NAME
    if not record.is_file():
        return None
    value = json.loads(record.read_text())
    return value if value.get("key") == stage.key else None


def stage_records(stages: Sequence[Stage], root: Path) -> list[dict]:
    """The ``stage.json`` of every done stage of ``stages``, in their order (each stage's wall time, estimate, code)."""
    return [record for stage in stages if (record := stage_record(stage, root)) is not None]


def record_codes(record: dict) -> list[dict | None]:
    """The code fingerprints a stage's record names, each once: of every attempt (records older than ``attempts``:
    its ``code``)."""
    codes: list[dict | None] = []
    for code in (*record.get("attempts", ()), record.get("code")):
        if code not in codes:
            codes.append(code)
    return codes


def _made(record: dict) -> str:
    """What identifies one making of a stage: the id its record holds (older records: when it finished)."""
    return record.get("made", record["finished"])


def inputs_made(stage: Stage, root: Path, plan: Mapping[str, Stage]) -> dict[str, str | None]:
    """Which making of each input of ``stage`` is in the folder now (None: the input is not done); a stage records
    this (``made_from``) when it starts, and is stale once it no longer holds."""
    records = {name: stage_record(plan[name], root) for name in stage.inputs}
    return {name: None if record is None else _made(record) for name, record in records.items()}


def stale_inputs(stage: Stage, root: Path, plan: Mapping[str, Stage]) -> list[str]:
    """The inputs of a done ``stage`` that are not what it was made from: not done (deleted, or made with another
    key), made again since (their record's ``made`` id is not the one ``stage`` recorded in ``made_from``; for
    records older than these ids: finished after ``stage``), or stale themselves. ``plan`` maps names to stages."""
    record = stage_record(stage, root)
    made_from = record.get("made_from")
    stale = []
    for name, made in inputs_made(stage, root, plan).items():
        if made is None:
            changed = True
        elif made_from is not None:
            changed = made != made_from.get(name)
        else:  # a record older than made_from: an input that finished after it was made again
            changed = stage_record(plan[name], root)["finished"] > record["finished"]
        if changed or stale_inputs(plan[name], root, plan):
            stale.append(name)
    return stale


def _attempts(stage: Stage, root: Path) -> dict | None:
    """``attempts.json`` of a stage folder: the codes of the runs of its command so far and the inputs it was made
    from (``made_from``); None where none was written (a fresh folder, or code that did not record attempts)."""
    path = root / stage.directory / ATTEMPTS_NAME
    return json.loads(path.read_text()) if path.is_file() else None


def stage_status(stage: Stage, root: Path, plan: Mapping[str, Stage] | None = None) -> str:
    """``done`` (recorded with this key), ``stale`` (done, but an input changed since: see :func:`stale_inputs`),
    ``resumable`` (a train stage with a checkpoint, made from its inputs as they are now) or ``pending``. The inputs
    are checked when ``plan`` is given."""
    if stage_record(stage, root) is not None:
        return STALE if plan is not None and stale_inputs(stage, root, plan) else DONE
    if stage.kind == "train" and (root / stage.output / CHECKPOINT / "train_config.json").is_file():
        made_from = (_attempts(stage, root) or {}).get("made_from")  # None: not known
        if plan is not None and made_from is not None and made_from != inputs_made(stage, root, plan):
            return PENDING  # its checkpoint was trained on inputs made again since: start over
        return RESUMABLE
    return PENDING


def checkpointed_step(stage: Stage, root: Path) -> int | None:
    """The training step LeRobot recorded in a train stage's ``checkpoints/last``; None without one."""
    step_file = (root / stage.output / CHECKPOINT).parent / "training_state" / "training_step.json"
    return int(json.loads(step_file.read_text())["step"]) if step_file.is_file() else None


def remaining_estimate_s(
    stage: Stage, root: Path, plan: Mapping[str, Stage] | None = None, status: str | None = None
) -> float:
    """The estimated seconds ``stage`` still needs: none when done, the share of its steps not yet checkpointed for a
    resumable training, else its whole estimate. ``status``: the stage's :func:`stage_status`, where known."""
    status = status or stage_status(stage, root, plan)
    if status == DONE:
        return 0.0
    step, steps = (checkpointed_step(stage, root), stage.info.get("steps")) if status == RESUMABLE else (None, None)
    return stage.estimate_s if step is None or not steps else stage.estimate_s * max(0.0, 1.0 - step / steps)


def stage_command(stage: Stage, root: Path, plan: Mapping[str, Stage] | None = None) -> list[str]:
    """The command that brings ``stage`` to done from its current state."""
    if stage_status(stage, root, plan) == RESUMABLE:
        return lerobot_resume_command(stage.output)
    return list(stage.command)


def format_duration(seconds: float) -> str:
    hours, rest = divmod(round(seconds), 3600)
    return f"{hours}h{rest // 60:02d}m" if hours else f"{rest // 60}m{rest % 60:02d}s"


def _check_inputs_known(stages: Sequence[Stage], plan: Mapping[str, Stage]) -> None:
    unknown = sorted({name for stage in stages for name in stage.inputs if name not in plan})
    if unknown:
        raise ValueError(
            f"inputs {unknown} are not among the stages given; pass every stage of the plan as plan_stages"
        )


def describe(stages: Sequence[Stage], root: Path, plan_stages: Sequence[Stage] | None = None) -> str:
    """The dry run: every stage with its status, estimated time and command, and the total still to run; inputs
    are looked up in ``plan_stages`` (by default ``stages``)."""
    plan = {stage.name: stage for stage in (plan_stages if plan_stages is not None else stages)}
    _check_inputs_known(stages, plan)
    lines, pending, done = [], 0.0, 0
    for stage in stages:
        status = stage_status(stage, root, plan)
        remaining = remaining_estimate_s(stage, root, plan, status)
        done += status == DONE
        pending += remaining
        shown = stage.estimate_s if status == DONE else remaining
        lines.append(f"{status:9s} {format_duration(shown):>7s}  {stage.name}  [{stage.directory}]")
        command = stage_command(stage, root, plan)
        lines.append("          $ " + " ".join([Path(command[0]).name, *command[1:]]))
    lines.append(
        f"{len(stages)} stages, {done} done; estimated time for the rest on this machine: {format_duration(pending)}"
    )
    return "\n".join(lines)


def run_stage(stage: Stage, root: Path, plan: Mapping[str, Stage] | None = None) -> float:
    """Run one stage to done in ``root`` (a stale one, see :func:`stale_inputs`, from an empty folder); returns its
    wall time in seconds."""
    folder = root / stage.directory
    made_from = None if plan is None else inputs_made(stage, root, plan)
    resumed_from_step = None
    if stage_status(stage, root, plan) == RESUMABLE:
        resumed_from_step = checkpointed_step(stage, root)
        command = lerobot_resume_command(stage.output)
        # a checkpoint without attempts.json was made by code that did not record itself
        attempts = _attempts(stage, root) or {"codes": [None], "made_from": made_from}
    else:
        command = list(stage.command)
        shutil.rmtree(folder, ignore_errors=True)
        attempts = {"codes": [], "made_from": made_from}
    folder.mkdir(parents=True, exist_ok=True)
    code = code_fingerprint()  # the code the stage's tool is about to import
    attempts["codes"].append(code)
    write_text_atomically(folder / ATTEMPTS_NAME, json.dumps(attempts, indent=2))
    start = time.monotonic()
    try:
        lock = _held_locks.get(root.resolve())
        run_command(command, log=folder / LOG_NAME, cwd=root, env=stage.env, pass_fds=() if lock is None else (lock,))
    except CommandError as error:
        raise CommandError(f"stage {stage.name} failed ({folder}): {error}") from error
    seconds = time.monotonic() - start
    record = {
        "name": stage.name,
        "key": stage.key,
        "command": [Path(stage.command[0]).name, *stage.command[1:]],
        "inputs": list(stage.inputs),
        "env": stage.env,
        "seconds": round(seconds, 1),  # of the last run of the command only
        "estimate_s": round(stage.estimate_s, 1),
        "resumed_from_step": resumed_from_step,  # the checkpoint that run resumed from (None: it started afresh)
        "finished": datetime.now(UTC).isoformat(timespec="seconds"),
        "made": uuid.uuid4().hex,  # this making of the stage, for the made_from of the stages made from it
        "code": code,
        "attempts": attempts["codes"],  # every run of the command into this folder, the last one ``code``
        "made_from": attempts["made_from"],  # the making of each input it was made from (None: without the plan)
    }
    write_text_atomically(folder / RECORD_NAME, json.dumps(record, indent=2))
    return seconds


def stages_from_other_code(stages: Sequence[Stage], root: Path, current: dict) -> list[tuple[Stage, dict | None]]:
    """The done stages a run of other code than ``current`` (or of unrecorded code) took part in, with that code."""
    other = []
    for stage in stages:
        record = stage_record(stage, root)
        if record is not None:
            foreign = [code for code in record_codes(record) if code != current]
            if foreign:
                other.append((stage, foreign[0]))
    return other


def run_stages(
    stages: Sequence[Stage],
    root: Path,
    *,
    max_hours: float | None = None,
    progress: bool = True,
    plan_stages: Sequence[Stage] | None = None,
) -> list[Stage]:
    """Run every stage not yet done, in order; returns the stages it ran.

    A stage whose inputs (looked up in ``plan_stages``, by default ``stages``) are not all done is skipped with a
    message, so that ``--only eval`` never evaluates a training that has not finished. With ``max_hours`` a stage
    after the first is started only if its estimate (for a resumable training, of the steps still to run) fits in the
    budget; the run then stops and a later call goes on from there. The progress bar counts estimated seconds, so its
    ETA follows the real pace.
    """
    by_name = {stage.name: stage for stage in (plan_stages if plan_stages is not None else stages)}
    _check_inputs_known(stages, by_name)
    todo = [stage for stage in stages if stage_status(stage, root, by_name) != DONE]
    remaining = {stage.name: remaining_estimate_s(stage, root, by_name) for stage in todo}
    budget_s = None if max_hours is None else max_hours * 3600.0
    bar = tqdm(
        total=round(sum(remaining.values())),
        unit="s",
        desc="egox-experiment",
        bar_format="{desc}: {percentage:3.0f}%|{bar}| {postfix} [{elapsed}<{remaining}]",
        disable=not progress,
    )
    current = code_fingerprint()
    by_code: dict[str, list[str]] = {}
    for stage, code in stages_from_other_code(stages, root, current):
        by_code.setdefault(describe_fingerprint(code), []).append(stage.name)
    for code, names in by_code.items():
        bar.write(
            f"note: {len(names)} done stages ({', '.join(names)}) were made by {code}, not by the running "
            f"{describe_fingerprint(current)}; they are kept (delete a stage's folder to make it again)"
        )
    ran: list[Stage] = []
    start = time.monotonic()
    for index, stage in enumerate(todo):
        waiting = [name for name in stage.inputs if stage_status(by_name[name], root, by_name) != DONE]
        if waiting:
            bar.write(f"skipped {stage.name}: its inputs {', '.join(waiting)} are not done")
            bar.update(round(remaining[stage.name]))
            continue
        elapsed = time.monotonic() - start
        if budget_s is not None and ran and elapsed + remaining[stage.name] > budget_s:
            left = sum(remaining[s.name] for s in todo[index:])
            bar.write(
                f"stopping within --max_hours {max_hours}: {len(todo) - index} stages left "
                f"(about {format_duration(left)}); run the same command again"
            )
            break
        bar.set_postfix_str(f"{index + 1}/{len(todo)} {stage.name}")
        seconds = run_stage(stage, root, by_name)
        bar.update(round(remaining[stage.name]))
        bar.write(
            f"done {stage.name} in {format_duration(seconds)} (estimated {format_duration(remaining[stage.name])})"
        )
        ran.append(stage)
    bar.close()
    return ran
