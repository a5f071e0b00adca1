"""A restored policy for notebooks and robots: raw images, states and task names in, robot
actions out, rebuilt from a checkpoint's own metadata (no config file needed).

    policy = ptr_jax.load_policy("runs/ptr_s0/finetune")   # or policy.load_policy(...)
    raw_actions = policy(images, states, "put the spoon in the pot")
"""

from __future__ import annotations

import dataclasses
import functools
import json

import jax
import ml_collections
import numpy as np

from ptr_jax import checkpoints
from ptr_jax.agents import get_agent
from ptr_jax.agents.common import AgentState
from ptr_jax.compatibility import config_from_json, stored_agent_config
from ptr_jax.data.labels import resize_frames
from ptr_jax.data.metadata import normalize_task
from ptr_jax.data.vocab import TaskVocabulary
from ptr_jax.types import ActionBounds


@functools.lru_cache(maxsize=None)
def _compiled_sample_actions(config_json: str, deterministic: bool):
  config = config_from_json(json.loads(config_json))
  return jax.jit(functools.partial(get_agent(config.kind).sample_actions, config=config,
                                   deterministic=deterministic))


@dataclasses.dataclass(frozen=True)
class Policy:
  """A restored policy: raw observations and task names in, raw robot actions out.

  Call it with images (B, H, W, 3) uint8 (resized to `image_size` when H, W differ), states
  (B, 7) float32 and tasks (one task name for the whole batch, or B names, aliases included);
  it returns (B, A) float32 actions in robot units (`action_bounds`). deterministic=True gives
  the mean action (tanh(mean) for PTR), as PTR evaluates; False samples and needs `rng`.
  """

  state: AgentState
  agent_config: ml_collections.ConfigDict
  vocab: TaskVocabulary
  action_bounds: ActionBounds
  image_size: int
  step: int
  metadata: dict

  def __call__(self, images, states, tasks, *, rng=None, deterministic: bool = True) -> np.ndarray:
    normalized = self.normalized_actions(images, states, tasks, rng=rng,
                                         deterministic=deterministic)
    return self.action_bounds.unnormalize(normalized)

  def normalized_actions(self, images, states, tasks, *, rng=None,
                         deterministic: bool = True) -> np.ndarray:
    """The same actions in [-1, 1]^A, as the networks produce them (what `envs.evaluate` takes).
    Task names are looked up as given, else normalised like dataset instructions."""
    images = np.asarray(images)
    if images.ndim != 4:
      raise ValueError(f"Policy: expected (B, H, W, 3) uint8 images, got shape {images.shape}")
    images = resize_frames(images, self.image_size)
    batch_size = images.shape[0]
    names = [tasks] * batch_size if isinstance(tasks, str) else list(tasks)
    if len(names) != batch_size:
      raise ValueError(f"Policy: {len(names)} task names for {batch_size} images")
    one_hot = self.vocab.one_hot(self.vocab.ids(
        name if name in self.vocab else normalize_task(name) for name in names))
    if not deterministic and rng is None:
      raise ValueError("Policy(deterministic=False) needs an rng key")
    sample = _compiled_sample_actions(self.agent_config.to_json_best_effort(sort_keys=True),
                                      deterministic)
    extra = () if deterministic else (rng,)
    actions = sample(self.state, images, np.asarray(states, np.float32), one_hot, *extra)
    return np.asarray(jax.device_get(actions), np.float32)


def load_policy(workdir: str, *, step: int | None = None) -> Policy:
  """The policy of checkpoint `step` (default: the latest) of a phase workdir, e.g.
  `load_policy("runs/ptr_s0/finetune", step=selection_record["selected_step"])`."""
  state, metadata, _ = checkpoints.restore(workdir, step=step)
  bounds = metadata["action_bounds"]
  return Policy(state=state, agent_config=stored_agent_config(metadata),
                vocab=TaskVocabulary.from_dict(metadata["vocab"]),
                action_bounds=ActionBounds(tuple(bounds["low"]), tuple(bounds["high"])),
                image_size=int(metadata["image_size"]), step=int(metadata["step"]),
                metadata=metadata)
