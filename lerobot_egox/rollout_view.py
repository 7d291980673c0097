"""Rerun recordings of a policy's rollout in an EgoX MuJoCo task, run the way ``lerobot-eval`` runs it.

The rollout is LeRobot's own ``lerobot_eval.rollout`` on a one-env ``egox`` vector env, with the policy and its
pre/post processors loaded as ``lerobot-eval`` loads them. After every ``select_action`` the view also asks the
policy for the action chunk it predicts from that step's observation (``predict_action_chunk``: the chunk
``select_action`` executes from whenever its action queue refills) and, for MXT+, for its dreams and the dreaming
target of the current frame (``MXTPlusPolicy.dream``).

Entities (timelines ``frame_index`` and ``time``; frame t is the observation before the step-t action):

- those of the episode view (:mod:`lerobot_egox.visualization`): ``camera/main``, ``world`` (F_u at the first
  frame), ``world/body`` (the current F_u), the EE poses and keypoints, ``world/body/targets/...`` (the executed
  action), ``masks/state/<slot>`` and ``masks/action/<slot>``, ``state/...``, ``embodiment`` and ``task``;
- ``world/executed/{side}_ee``: the EE path from frame 0 to frame t, in the ``world`` frame;
- ``world/predicted/{side}_ee``: the EE positions of the chunk predicted at frame t, in the ``world`` frame: each
  chunk step's EE target is placed in the current F_u moved by the chunk's predicted body motion
  (:func:`predicted_ee_positions`);
- ``policy/action_chunk``: the predicted chunk (chunk_size, 57) as a tensor; ``policy`` (text);
- ``outcome/success`` (0/1, the env's ``is_success`` after the step-t action), ``outcome/score`` (the task score
  after it: the env's rewards are the score's increments), ``outcome/reward`` and ``outcome/credits/<credit>``
  (each of the task's credits after it, e.g. Scoop's ``grasped``, ``collected``, ``in_bin``, ``returned``; the score
  is their mean);
- ``dreaming/cosine/offset_<k>`` (MXT+ with dreaming): at frame t, the cosine similarity of the dream made at
  frame t - k for offset k with the dreaming target (the centred EMA-teacher latent) of frame t.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import rerun as rr
import torch

from lerobot_egox import geometry, layout
from lerobot_egox.embodiments import EmbodimentSpec, get_embodiment
from lerobot_egox.visualization import AXIS_LENGTH, log_vector

if TYPE_CHECKING:
    from lerobot.configs.policies import PreTrainedConfig

EXECUTED_COLOR = (60, 200, 80)
PREDICTED_COLOR = (230, 60, 200)
LINE_RADIUS = 0.003  # metres
BODY_SLOT = layout.ACTION.offsets["body_pose"]


@dataclass
class Rollout:
    """One rollout, frame by frame: T frames, the observations before each of the T actions."""

    policy_type: str
    policy_path: str
    embodiment: EmbodimentSpec
    instruction: str
    images: np.ndarray  # (T, H, W, 3) uint8
    states: np.ndarray  # (T, 105)
    state_masks: np.ndarray  # (T, 105)
    action_masks: np.ndarray  # (T, 57)
    actions: np.ndarray  # (T, 57), the executed actions
    chunks: np.ndarray  # (T, chunk_size, 57), the chunk predicted from each frame
    rewards: np.ndarray  # (T,)
    successes: np.ndarray  # (T,) bool, the env's is_success after each action
    dream_offsets: tuple[int, ...]  # () without dreaming
    dream_cosines: np.ndarray  # (T, len(dream_offsets)), NaN at frames before the offset
    credits: dict[str, np.ndarray]  # credit name -> (T,), the task's credit after each action

    @property
    def scores(self) -> np.ndarray:
        """(T,) the task score after each action (the env's rewards are its increments from 0 at the reset)."""
        return np.cumsum(self.rewards)

    @property
    def success(self) -> bool:
        return bool(self.successes.any())

    def summary(self) -> str:
        """One line: steps, success, final score, the final credits and the mean dream cosine per offset."""
        text = f"{len(self.actions)} steps, {'success' if self.success else 'no success'}, score {self.scores[-1]:.3f}"
        if self.credits:
            text += " (" + ", ".join(f"{name} {values[-1]:.2f}" for name, values in self.credits.items()) + ")"
        for k, cosine in zip(self.dream_offsets, self.dream_cosines.T, strict=True):
            if not np.isnan(cosine).all():
                text += f", dream cosine at +{k} frames {np.nanmean(cosine):.3f}"
        return text


class _PolicyProbe:
    """Keeps the preprocessed batch of each step and, after ``select_action``, asks the policy for the chunk and the
    dreams of that batch (LeRobot's rollout calls ``preprocess`` and ``after_select_action`` once per step). Also
    keeps the episode's instruction, which the rollout puts in each observation's ``task``."""

    def __init__(self, preprocessor: Any, postprocessor: Any, env_postprocessor: Any) -> None:
        self._preprocessor = preprocessor
        self._postprocessor = postprocessor
        self._env_postprocessor = env_postprocessor
        self._batch: dict | None = None
        self.instruction = ""
        self.chunks: list[np.ndarray] = []
        self.dreams: list[np.ndarray] = []
        self.dream_targets: list[np.ndarray] = []

    def preprocess(self, observation: dict) -> dict:
        self.instruction = self.instruction or observation["task"][0]
        self._batch = self._preprocessor(observation)
        return self._batch

    def after_select_action(self, policy: Any) -> None:
        from lerobot.utils.constants import ACTION

        with torch.inference_mode():
            chunk = self._postprocessor(policy.predict_action_chunk(self._batch)[0])  # chunk steps as a batch
            self.chunks.append(self._env_postprocessor({ACTION: chunk})[ACTION].cpu().numpy())
            dreamed = policy.dream(self._batch) if callable(getattr(policy, "dream", None)) else None
        if dreamed is not None:
            self.dreams.append(dreamed[0][0].float().cpu().numpy())
            self.dream_targets.append(dreamed[1][0].float().cpu().numpy())


def dream_cosines(dreams: np.ndarray, targets: np.ndarray, offsets: tuple[int, ...]) -> np.ndarray:
    """(T, K) cosine similarity of the dream of frame t - k at offset k (``dreams`` (T, K, d)) with the target of
    frame t (``targets`` (T, d)); NaN where t < k."""
    out = np.full((len(targets), len(offsets)), np.nan)
    for j, k in enumerate(offsets):
        if k < len(targets):
            dreamed = torch.as_tensor(dreams[: len(targets) - k, j])
            out[k:, j] = torch.nn.functional.cosine_similarity(dreamed, torch.as_tensor(targets[k:]), dim=-1).numpy()
    return out


def _checkpoint_config(policy_path: str | Path, device: str) -> PreTrainedConfig:
    """The checkpoint's policy config, set to run on ``device``, with clear errors for what cannot drive the env."""
    from lerobot.configs.policies import PreTrainedConfig

    path = Path(policy_path)
    if not (path / "config.json").is_file():
        raise FileNotFoundError(
            f"{path}: no policy checkpoint here (config.json is missing); pass a pretrained_model directory, "
            "e.g. outputs/train/checkpoints/last/pretrained_model"
        )
    config = PreTrainedConfig.from_pretrained(path)
    config.pretrained_path = path
    config.device = device
    if layout.IMAGE_KEY not in config.input_features:
        raise ValueError(f"{path}: the policy has no {layout.IMAGE_KEY} input, so it cannot drive an EgoX env")
    return config


def run_rollout(
    policy_path: str | Path,
    embodiment: str,
    task: str,
    variant: str = "id",
    seed: int = 0,
    episode_length: int = 0,
    device: str = "cpu",
) -> Rollout:
    """Run the checkpoint at ``policy_path`` for one episode of ``egox`` (``episode_length`` 0: the task's
    default) from ``seed``, through LeRobot's ``lerobot_eval.rollout``. The env renders at the policy's image size."""
    from lerobot.envs.factory import make_env, make_env_pre_post_processors
    from lerobot.envs.utils import close_envs
    from lerobot.policies.factory import make_policy, make_pre_post_processors
    from lerobot.scripts.lerobot_eval import rollout
    from lerobot.utils.constants import ACTION, OBS_STR
    from lerobot.utils.random_utils import set_seed

    from lerobot_egox.envs.configuration_egox import EgoXEnvConfig

    policy_config = _checkpoint_config(policy_path, device)
    image_size = tuple(policy_config.input_features[layout.IMAGE_KEY].shape[1:])
    env_config = EgoXEnvConfig(
        embodiment=embodiment, task=task, variant=variant, image_size=image_size, episode_length=episode_length
    )
    set_seed(seed)
    policy = make_policy(policy_config, env_cfg=env_config)
    policy.eval()
    preprocessor, postprocessor = make_pre_post_processors(
        policy_cfg=policy_config,
        pretrained_path=policy_config.pretrained_path,
        preprocessor_overrides={
            "device_processor": {"device": device},
            "rename_observations_processor": {"rename_map": {}},
        },
    )
    env_preprocessor, env_postprocessor = make_env_pre_post_processors(env_cfg=env_config, policy_cfg=policy_config)
    probe = _PolicyProbe(preprocessor, postprocessor, env_postprocessor)
    envs = make_env(env_config, n_envs=1)
    env = envs[env_config.task_group][0]
    try:
        with torch.no_grad():
            data = rollout(
                env=env,
                policy=policy,
                env_preprocessor=env_preprocessor,
                env_postprocessor=env_postprocessor,
                preprocessor=probe.preprocess,
                postprocessor=postprocessor,
                seeds=[seed],
                return_observations=True,
                predicted_latents_callback=probe.after_select_action,
            )
    finally:
        close_envs(envs)
    steps = data[ACTION].shape[1]
    actions = data[ACTION][0].numpy()
    rewards = data["reward"][0].numpy().astype(np.float64)
    observations = {key: value[0, :steps].numpy() for key, value in data[OBS_STR].items()}  # the last one is after
    offsets = tuple(policy.config.dream_offsets) if probe.dreams else ()
    cosines = dream_cosines(np.stack(probe.dreams), np.stack(probe.dream_targets), offsets) if offsets else None
    return Rollout(
        policy_type=policy_config.type,
        policy_path=str(policy_path),
        embodiment=get_embodiment(embodiment),
        instruction=probe.instruction,
        images=np.round(observations[layout.IMAGE_KEY].transpose(0, 2, 3, 1) * 255).astype(np.uint8),
        states=observations[layout.STATE_KEY],
        state_masks=observations[layout.STATE_MASK_KEY],
        action_masks=observations[layout.ACTION_MASK_KEY],
        actions=actions,
        chunks=np.stack(probe.chunks),
        rewards=rewards,
        successes=data["success"][0].numpy().astype(bool),
        dream_offsets=offsets,
        dream_cosines=cosines if cosines is not None else np.zeros((steps, 0)),
        credits=replay_credits(embodiment, task, variant, seed, actions, np.cumsum(rewards)),
    )


def replay_credits(
    embodiment: str, task: str, variant: str, seed: int, actions: np.ndarray, scores: np.ndarray
) -> dict[str, np.ndarray]:
    """The task's credits after each of ``actions`` (T, 57), replayed in a fresh env (physics only, no rendering)
    from ``seed``: LeRobot's rollout keeps only the reward, and the env is deterministic. ``scores`` (T,), the score
    the rollout recorded after each action, checks the replay."""
    from lerobot_egox.envs.egox_env import EgoXEnv

    env = EgoXEnv(embodiment, task, variant, obs_type="agent_pos")
    replayed, credits = np.zeros(len(actions)), []
    try:
        env.reset(seed=seed)
        for t, action in enumerate(actions):
            replayed[t] = env.step(action)[4]["score"]
            credits.append(env.credits)
    finally:
        env.close()
    if not np.allclose(replayed, scores, atol=1e-6):
        t = int(np.flatnonzero(~np.isclose(replayed, scores, atol=1e-6))[0])
        raise RuntimeError(
            f"{embodiment}/{task}/{variant} seed {seed}: replaying the rollout's actions gave score {replayed[t]:.4f} "
            f"after step {t} where the rollout had {scores[t]:.4f}; the env is not deterministic, so no credits"
        )
    names = credits[0] if credits else {}
    return {name: np.array([step[name] for step in credits], dtype=np.float64) for name in names}


def _world_from_body(state: np.ndarray, state_mask: np.ndarray) -> np.ndarray:
    """The current F_u in the ``world`` frame (F_u at the first frame): the state's body pose, identity if masked."""
    body = layout.STATE.offsets["body_pose"]
    return geometry.transform_from_pose9(state[body]) if state_mask[body].all() else np.eye(4)


def predicted_ee_positions(chunk: np.ndarray, side: str, world_from_body: np.ndarray) -> np.ndarray:
    """(chunk_size, 3) EE positions of a predicted ``chunk`` in the ``world`` frame, from the current body pose
    ``world_from_body``.

    Each step's EE target is in the F_u of the step that executes it. That F_u is the current one moved by the
    chunk's body pose targets relative to its first step (EgoScale's chunk-relative poses), so an embodiment that
    does not move its body is drawn from where it is, whatever absolute body pose the policy predicts. A step whose
    body pose target (or the first step's) is not a usable pose keeps the current F_u."""
    body = chunk[:, BODY_SLOT].astype(np.float64)
    usable = np.isfinite(body).all(-1) & ~geometry.rot6d_is_degenerate(body[:, 3:])
    relative = np.broadcast_to(np.eye(4), (len(chunk), 4, 4)).copy()
    if usable[0]:  # then step 0 leads the usable steps, and chunk_relative is relative to it
        relative[usable] = geometry.chunk_relative(geometry.transform_from_pose9(body[usable]))
    ee = chunk[:, layout.ACTION.offsets[f"{side}_ee_pose"]][:, :3]
    return geometry.transform_points(world_from_body @ relative, ee[:, None, :])[:, 0]


def log_rollout(rec: rr.RecordingStream, rollout: Rollout) -> int:
    """Log ``rollout`` to ``rec`` (entities in the module docstring); returns the number of frames logged."""
    spec = rollout.embodiment
    rec.log("world", rr.ViewCoordinates.FLU, rr.TransformAxes3D(2 * AXIS_LENGTH), static=True)
    rec.log("policy", rr.TextLog(f"{rollout.policy_type} from {rollout.policy_path}"), static=True)
    executed: dict[str, list[np.ndarray]] = {side: [] for side in spec.sides}
    scores = rollout.scores
    for t in range(len(rollout.actions)):
        rec.set_time("frame_index", sequence=t)
        rec.set_time("time", duration=t / layout.FPS)
        if t == 0:
            rec.log("embodiment", rr.TextLog(f"{spec.name} (id {spec.id}): {spec.description}"))
            rec.log("task", rr.TextLog(rollout.instruction))
        rec.log("embodiment/id", rr.Scalars(float(spec.id)))
        rec.log("camera/main", rr.Image(rollout.images[t]))
        state, state_mask = rollout.states[t], rollout.state_masks[t]
        log_vector(rec, layout.STATE, state, state_mask, spec, "")
        log_vector(rec, layout.ACTION, rollout.actions[t], rollout.action_masks[t], spec, "targets/")
        world_from_body = _world_from_body(state, state_mask)
        for side in spec.sides:
            ee = layout.STATE.offsets[f"{side}_ee_pose"]
            if state_mask[ee].all():
                executed[side].append(geometry.transform_points(world_from_body, state[ee][None, :3])[0])
            if executed[side]:
                path = rr.LineStrips3D([np.stack(executed[side])], colors=EXECUTED_COLOR, radii=LINE_RADIUS)
                rec.log(f"world/executed/{side}_ee", path)
            predicted = predicted_ee_positions(rollout.chunks[t], side, world_from_body)
            chunk_path = rr.LineStrips3D([predicted], colors=PREDICTED_COLOR, radii=LINE_RADIUS)
            rec.log(f"world/predicted/{side}_ee", chunk_path)
        rec.log("policy/action_chunk", rr.Tensor(rollout.chunks[t], dim_names=("step", "dimension")))
        rec.log("outcome/success", rr.Scalars(float(rollout.successes[t])))
        rec.log("outcome/score", rr.Scalars(float(scores[t])))
        rec.log("outcome/reward", rr.Scalars(float(rollout.rewards[t])))
        for name, values in rollout.credits.items():
            rec.log(f"outcome/credits/{name}", rr.Scalars(float(values[t])))
        for j, k in enumerate(rollout.dream_offsets):
            if t >= k:
                rec.log(f"dreaming/cosine/offset_{k}", rr.Scalars(float(rollout.dream_cosines[t, j])))
    return len(rollout.actions)


def record_rollout(rollout: Rollout, save: str | Path | None = None) -> rr.RecordingStream:
    """A recording of ``rollout``, streamed to the ``.rrd`` file ``save`` when given (else kept in memory)."""
    rec = rr.RecordingStream("egox", recording_id=f"rollout-{rollout.embodiment.name}-{Path(rollout.policy_path).name}")
    if save is not None:
        Path(save).parent.mkdir(parents=True, exist_ok=True)
        rec.save(str(save))
    else:
        rec.memory_recording()
    log_rollout(rec, rollout)
    rec.flush()
    return rec
