r"""Can the simulated demonstrations be imitated at all? BC, and PTR's CQL, from the true state.

  python -m experiments.probes.state_bc --demos=5,25,100          # the bin-sort target task
  python -m experiments.probes.state_bc --suite=pick_place --demos=10,100   # the single pick-and-place
  python -m experiments.probes.state_bc --demos=100 --hold_vertical
  python -m experiments.probes.state_bc --demos=100 --demo_config=noise=0.0
  python -m experiments.probes.state_bc --demos=5 --features=slots --prior   # + the table's prior data
  python -m experiments.probes.state_bc --learner=cql --demos=5 --features=slots --prior \
      --pretrain_steps=4000 --checkpoints=4                            # PTR, perception solved
  python -m experiments.probes.state_bc --learner=cql --demos=25 --features=slots --prior \
      --pretrain_steps=4000 --agent_override=cql.actor_bc_weight=10.0   # a what-if of its config

A probe of the data, not a method of the table: a policy trained on privileged features instead
of images. --learner=bc: an MLP fitted by MSE, i.e. BC with perception solved; --learner=cql: the
table's PTR learner (ptr_jax.agents.cql with the sim config's CQL), the features entering as
the proprio input of its policy and critic and its images blank. features=objects: the 7-D EEF
state, every object's position, offset from the EEF and quaternion, and the task's containers'
centres relative to the EEF (what the scripted demonstrator reads); features=slots: the same in
a layout shared by every setup of the suite (the task's objects in order, then its distractors,
and its containers, each slot padded and flagged when empty); features=proprio: the 7-D state
alone (a policy blind to the scene). With --prior (features slots or proprio) each number of
demos and seed is trained on the target task's demos alone (unless --notarget_rows) and with the
suite's pre-training data (the table's, unrendered) carrying a one-hot task id: each batch a
fraction --tau prior, from the start (BC joint, CQL joint) or after --pretrain_steps on the prior
alone (BC finetune, PTR). That says what the prior data can give a policy at all
(--prior_per_setup records more of it than the table has). If such a policy succeeds where the
image policies of the table fail, their failure lies in learning to see; if it fails too, the
method fails on these demonstrations at that number of demos whatever the perception. The MSEs
are the table's (mean over the action dimensions of normalised actions, per held-out
trajectory), and the first grasp's measures the evaluation's (EvalResult: how far from the
object, horizontally and vertically, the gripper first closes, how often the object is lifted,
and how often each object is placed). Rewards and terminals are the table's (the last 3 steps,
`TransitionConfig`).

For each number of demos N and each seed: records N demonstrations of the task without rendering
(the first are the table's own demos of it: the same dataset, setup and generation seed as
launch.generate_data; 5 for the bin-sort target, 100 for pick_place, 42 per domain for a prior
task), trains the learner on them (normalised actions, as the table's learner sees them) and, at
--checkpoints evenly spaced steps of the last phase, measures its action MSE and the table's
selection score (CQL: the mean Spearman rho of Q against time; BC: minus the action MSE) on
the held-out demos (generation seed + 1, as the table's selection) and evaluates its
deterministic action on the task's evaluation initial states (the table's, C back end). Prints
a markdown table, with more than one checkpoint also the checkpoint the score selects and the
score's rank correlation with success over the checkpoints; --json_rows writes the rows (a CQL
learner's with its held-out Q curves and the demos' returns, which
`benchmarks/selection_rules.py` reads).
"""

from __future__ import annotations

import functools
import hashlib
import itertools
import os
import pickle
import time
from typing import NamedTuple

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
from absl import app, flags  # noqa: E402

FLAGS = flags.FLAGS
MIN_SPREAD = 0.05   # [m] or [rad]: the smallest feature spread the inputs are standardised by
TASK_SLOTS, DISTRACTOR_SLOTS = 2, 1   # object slots of the "slots" layout (bin-sort: 2 + 1)
flags.DEFINE_string("suite", "bin_sort", "Simulation suite.")
flags.DEFINE_string("task", "", "A task of the suite (default: its first target task); a "
                    "pre-training task is evaluated in its first setup's domain.")
flags.DEFINE_list("demos", ["5", "25", "100"], "Numbers of training demonstrations.")
flags.DEFINE_enum("features", "objects", ["objects", "slots", "proprio"],
                  "objects: state, object poses and container centres; slots: the same in a "
                  "layout shared by the suite's setups; proprio: the state alone.")
flags.DEFINE_bool("prior", False, "Also train jointly with the suite's pre-training demos "
                  "(the table's prior data), task-conditioned; needs --features=slots or proprio.")
flags.DEFINE_bool("target_rows", True, "With --prior: also train on the target demos alone.")
flags.DEFINE_integer("prior_per_setup", 0, "With --prior: demos per pre-training setup (0: "
                     "the table's, the suite's episodes_per_setup; more are recorded beyond it).")
flags.DEFINE_enum("learner", "bc", ["bc", "cql"],
                  "bc: an MLP fitted by MSE; cql: the table's PTR learner (multi-task CQL, "
                  "ptr_jax.agents.cql) with the features as its proprio input, images blank.")
flags.DEFINE_integer("pretrain_steps", 0, "With --prior: steps on the prior data alone before "
                     "the --train_steps on mixed batches (pre-train, then fine-tune: PTR, BC "
                     "finetune); 0: mixed batches from the start (BC joint, CQL joint).")
flags.DEFINE_integer("checkpoints", 1, "Evenly spaced steps of the last phase at which each "
                     "policy is measured and evaluated (1: its end); with more, a summary gives "
                     "the checkpoint the selection score picks and the score's rank correlation "
                     "with success.")
flags.DEFINE_multi_string(
    "agent_override", [], "With --learner=cql: an override KEY=VALUE of its agent config (repeat "
    "the flag for more; update_step's --set), e.g. --agent_override=optim.policy_lr=3e-4 "
    "--agent_override=cql.actor_bc_weight=1.0.")
flags.DEFINE_float("tau", 0.9, "With --prior: the prior's share of each batch (the table's tau).")
flags.DEFINE_bool("hold_vertical", False,
                  "Replace the policy's roll and pitch commands by the demonstrator's rule (turn "
                  "back to vertical): what their drift costs.")
flags.DEFINE_multi_string(
    "demo_config", [], "An override NAME=VALUE of the scripted demonstrator's behaviour "
    "(envs.demonstrator.DemoConfig; repeat the flag for more), e.g. noise=0.0 or "
    "speed=(0.02,0.02): which of it makes the demonstrations hard to imitate. Training and "
    "held-out demos both use them (then they are no longer the table's).")
flags.DEFINE_integer("heldout_demos", 20, "Held-out demonstrations for the action MSE.")
flags.DEFINE_integer("train_steps", 5000, "Training steps per policy.")
flags.DEFINE_integer("batch_size", 256, "Training batch size.")
flags.DEFINE_list("hidden", ["256", "256", "256"], "MLP hidden widths.")
flags.DEFINE_float("learning_rate", 1e-3, "Adam learning rate.")
flags.DEFINE_list("train_seeds", ["0", "1", "2"],
                  "Training seeds (initialisation and batch order).")
flags.DEFINE_integer("episodes", 50, "Evaluation episodes per seed.")
flags.DEFINE_integer("max_steps", 0, "Evaluation step limit (0: the suite's for the task).")
flags.DEFINE_integer("data_seed", 0, "Generation seed of the training demos (the table's: 0).")
flags.DEFINE_integer("eval_seed", 0, "Seed of the evaluation initial states (the table's: 0).")
flags.DEFINE_integer("workers", 2, "Processes recording demonstrations.")
flags.DEFINE_string(
    "cache_dir", "runs/state_bc_cache", "Where recorded demonstrations are kept for the next "
    "run, one file per set of jobs, seed, --demo_config, MuJoCo version and envs/ source (any "
    "change records them again); empty: record every time.")
flags.DEFINE_string("video_dir", "", "If set, GIFs of each policy's first episodes go here.")
flags.DEFINE_string("json_rows", "", "If set, write the rows as JSON here.")


def scene_features(setup, states, object_poses, kind: str):
  """(N, F) float32 policy input from states (N, 7) and object poses (N, K, 7)."""
  states = np.asarray(states, np.float32)
  if kind == "proprio":
    return states
  eef = states[:, None, :3]
  poses = np.asarray(object_poses, np.float32)
  containers = np.stack([setup.scene.container_center(name) for name in setup.task.containers])
  to_containers = containers[None, :, :2] - states[:, None, :2]
  n = states.shape[0]
  if kind == "slots":
    return _slot_features(setup, states, poses, to_containers)
  return np.concatenate([states, poses[..., :3].reshape(n, -1),
                         (poses[..., :3] - eef).reshape(n, -1), poses[..., 3:].reshape(n, -1),
                         to_containers.reshape(n, -1)], axis=1).astype(np.float32)


def _padded(rows: np.ndarray, slots: int) -> np.ndarray:
  """(N, k, D) -> (N, slots, D + 1): the k rows then empty slots, each with a presence flag."""
  n, k, d = rows.shape
  if k > slots:
    raise ValueError(f"{k} entries for {slots} slots")
  out = np.zeros((n, slots, d + 1), np.float32)
  out[:, :k, :d], out[:, :k, d] = rows, 1.0
  return out


def _slot_features(setup, states, poses, to_containers):
  """The "slots" layout: the state, then per object slot (the task's objects in order, padded to
  TASK_SLOTS, then its distractors, padded to DISTRACTOR_SLOTS) its position, offset from the
  EEF, quaternion and a presence flag, then per container slot (the task's, padded to
  TASK_SLOTS) its offset from the EEF and a presence flag."""
  n, k = states.shape[0], len(setup.task.objects)
  objects = np.concatenate([poses[..., :3], poses[..., :3] - states[:, None, :3], poses[..., 3:]],
                           axis=-1)
  parts = [states, _padded(objects[:, :k], TASK_SLOTS), _padded(objects[:, k:], DISTRACTOR_SLOTS),
           _padded(to_containers, TASK_SLOTS)]
  return np.concatenate([part.reshape(n, -1) for part in parts], axis=1).astype(np.float32)


def demo_config(overrides):
  """The scripted demonstrator's envs.demonstrator.DemoConfig with overrides "NAME=VALUE"
  (Python literals)."""
  import ast
  import dataclasses

  from envs import demonstrator

  names = {field.name for field in dataclasses.fields(demonstrator.DemoConfig)}
  overrides_by_name = {}
  for item in overrides:
    name, _, value = item.partition("=")
    if name not in names:
      raise ValueError(f"--demo_config {item!r}: DemoConfig has no field {name!r}; "
                       f"fields: {sorted(names)}")
    overrides_by_name[name] = ast.literal_eval(value)
  return demonstrator.DemoConfig(**overrides_by_name)


def record(spec, setup, count: int, seed: int):
  """`count` demonstrations of `setup` (no rendering): the dataset `spec`'s own demonstrations of
  it first (those of the table's data for seed 0), then more under another dataset name.
  Returns the features per step and the learner's labels (`EpisodeLabels`), each a list over
  demos, and the demos' median first-close offset and height [m] (EvalResult's: where the
  demonstrator closes)."""
  from envs import evaluation, generation, robot, suites

  jobs = [job for job in generation.dataset_jobs(spec, "full") if job.setup == setup]
  jobs += [generation.EpisodeJob(spec.name + "_extra", i, setup, suites.horizon(setup.task))
           for i in range(max(0, count - len(jobs)))]
  results = _record(jobs[:count], seed, spec.name)
  at_close = []
  for _, r, _ in results:
    first = np.argmax(r.actions[:, 6] < robot.GRIPPER_THRESHOLD)
    at_close.append((evaluation.close_offset(r.states[first], r.object_poses[first]),
                     evaluation.close_height(r.states[first], r.object_poses[first])))
  return (*_training_pairs(results), tuple(float(m) for m in np.median(at_close, axis=0)))


def record_prior(suite, per_setup: int, seed: int):
  """`per_setup` pre-training demos of each of the suite's prior setups (unrendered): the
  table's first (its data for seed 0, `episodes_per_setup` of each), then more under another
  dataset name. Returns (features per step, labels, task instruction), each a list over demos."""
  from envs import generation, suites

  spec = suite.prior
  jobs = [job for job in generation.dataset_jobs(spec, "full")
          if job.index % spec.episodes_per_setup < per_setup]
  jobs += [generation.EpisodeJob(spec.name + "_prior_extra", i, setup,
                                 suites.horizon(setup.task))
           for i, setup in enumerate(setup for setup in spec.setups
                                     for _ in range(per_setup - spec.episodes_per_setup))]
  results = _record(jobs, seed, spec.name)
  return (*_training_pairs(results), [job.setup.task.instruction for job, _, _ in results])


def _record(jobs, seed: int, description: str):
  """generation.record_jobs without rendering, read from --cache_dir when these jobs were
  recorded before with the same seed, demonstrator config and simulator."""
  from envs import generation

  config = demo_config(FLAGS.demo_config)
  path = _cache_path(jobs, seed, config) if FLAGS.cache_dir else None
  if path and os.path.exists(path):
    with open(path, "rb") as file:
      return pickle.load(file)
  results = [(job, recordings[-1], attempts) for job, recordings, attempts in
             generation.record_jobs(jobs, seed=seed, image_size=None, workers=FLAGS.workers,
                                    description=f"{description} seed {seed}",
                                    demo_config=config)]
  if path:
    os.makedirs(FLAGS.cache_dir, exist_ok=True)
    with open(path + ".tmp", "wb") as file:
      pickle.dump(results, file)
    os.replace(path + ".tmp", path)  # a run killed mid-write leaves no half file
  return results


def _cache_path(jobs, seed: int, config) -> str:
  """The cache file of a recording: a digest of the jobs, seed and DemoConfig, the MuJoCo
  version and the source of every module under envs/ (the simulator and the demonstrator)."""
  import mujoco

  import envs

  digest = hashlib.sha256(repr((list(jobs), seed, config, mujoco.__version__)).encode())
  root = os.path.dirname(envs.__file__)
  for name in sorted(os.listdir(root)):
    if name.endswith(".py"):
      with open(os.path.join(root, name), "rb") as file:
        digest.update(name.encode() + file.read())
  return os.path.join(FLAGS.cache_dir, f"demos_{digest.hexdigest()[:20]}.pkl")


def _training_pairs(results):
  """Each recording's features (with its own setup) and its labels as the table's learner sees
  them (normalised actions; rewards and terminals on the last steps, `TransitionConfig`)."""
  from ptr_jax.data.labels import TransitionConfig, label_episode

  config = TransitionConfig()
  return ([scene_features(job.setup, r.states, r.object_poses, FLAGS.features)
           for job, r, _ in results], [label_episode(r.actions, config) for _, r, _ in results])


class Transitions(NamedTuple):
  """Steps of demonstrations as the probe's learners read them, row-aligned: features (N, F),
  tasks (N, V) one-hot (V = 0: no task input), actions (N, 7) normalised, rewards (N,), masks
  (N,) and the features at the next step (N, F)."""

  features: np.ndarray
  tasks: np.ndarray
  actions: np.ndarray
  rewards: np.ndarray
  masks: np.ndarray
  next_features: np.ndarray

  @property
  def inputs(self) -> np.ndarray:
    """The BC policy's input: the features with the task's one-hot appended."""
    return np.concatenate([self.features, self.tasks], axis=1)

  def take(self, rows) -> "Transitions":
    return Transitions(*(field[rows] for field in self))

  @staticmethod
  def concat(parts) -> "Transitions":
    return Transitions(*(np.concatenate(fields) for fields in zip(*parts)))


def transitions(features, labels, tasks) -> Transitions:
  """One `Transitions` from per-demo features (T_i, F), `EpisodeLabels` and one-hot task rows
  (V,) (an empty row: no task input)."""
  tasks = [np.broadcast_to(np.asarray(task, np.float32), (len(x), len(task)))
           for x, task in zip(features, tasks)]
  return Transitions(np.concatenate(features), np.concatenate(tasks),
                     *(np.concatenate([getattr(label, name) for label in labels])
                       for name in ("actions", "rewards", "masks")),
                     np.concatenate([x[label.next_steps] for x, label in zip(features, labels)]))


def one_hot_task(task: str, vocab) -> np.ndarray:
  """(V,) float32: `task`'s one-hot id in the TaskVocabulary `vocab`."""
  return vocab.one_hot(np.asarray([vocab.id(task)]))[0].astype(np.float32)


def _standardiser(inputs: np.ndarray):
  """(mean, spread) of inputs (N, F), no spread below MIN_SPREAD: roll and pitch (held at 0 by
  the demonstrator) or a resting object's quaternion barely vary in the demos, and dividing by
  their spread would turn an evaluation's small deviation into a huge input."""
  return inputs.mean(0), np.maximum(inputs.std(0), MIN_SPREAD)


class MSEPolicy:
  """The BC learner: an MLP on the standardised BC inputs (`Transitions.inputs`), fitted by MSE
  with Adam, its actions tanh-squashed into [-1, 1]."""

  def __init__(self, data: Transitions, seed: int):
    import flax.linen as nn
    import jax
    import jax.numpy as jnp
    import optax

    mean, std = _standardiser(data.inputs)
    hidden = [int(h) for h in FLAGS.hidden]

    class MLP(nn.Module):
      @nn.compact
      def __call__(self, x):
        x = (x - mean) / std
        for width in hidden:
          x = nn.relu(nn.Dense(width)(x))
        return jnp.tanh(nn.Dense(data.actions.shape[1])(x))

    model = MLP()
    self.params = model.init(jax.random.PRNGKey(seed), data.inputs[:1])
    optimizer = optax.adam(FLAGS.learning_rate)
    self.opt_state = optimizer.init(self.params)

    @jax.jit
    def step(params, opt_state, x, y):
      loss, grads = jax.value_and_grad(
          lambda p: jnp.mean((model.apply(p, x) - y) ** 2))(params)
      updates, opt_state = optimizer.update(grads, opt_state)
      return optax.apply_updates(params, updates), opt_state, loss

    self._step, self._apply = step, jax.jit(model.apply)

  def update(self, batch: Transitions) -> float:
    self.params, self.opt_state, loss = self._step(self.params, self.opt_state, batch.inputs,
                                                   batch.actions)
    return loss

  def act(self, features, tasks) -> np.ndarray:
    return np.array(self._apply(self.params, np.concatenate([features, tasks], axis=1)))

  def score(self, heldout: list[Transitions], action_mse: float) -> dict[str, float]:
    """The table's BC selection score: minus the held-out action MSE."""
    del heldout
    return {"selection_score": -action_mse}


class CQLAgent:
  """The table's PTR learner (`ptr_jax.agents.cql`, the sim config's CQL: alpha, discount,
  learning rates, critic ensemble, action at every critic layer) with perception solved: the
  standardised features enter as the proprio input of policy and critic, the images are blank
  (a 4x4 frame through a small conv encoder, a constant), the MLP widths are --hidden and
  --agent_override sets the rest."""

  IMAGE_SIZE = 4

  def __init__(self, data: Transitions, seed: int):
    import jax

    from benchmarks.common import apply_overrides
    from experiments.configs import ptr_sim
    from ptr_jax.agents import cql

    config = ptr_sim.cql_agent(smoke=False)
    config.encoder.update(architecture="small_conv", pooling="avg", embed_dim=8)
    config.augment.enabled = False
    config.critic.use_states = config.policy.use_states = True
    config.critic.hidden_dims = config.policy.hidden_dims = tuple(int(h) for h in FLAGS.hidden)
    apply_overrides(config, FLAGS.agent_override)
    self.config = config
    self.mean, self.std = _standardiser(data.features)
    self.state = cql.create(config, jax.random.key(seed), self._batch(data.take(slice(0, 2))))
    self._update = jax.jit(functools.partial(cql.update, config=config), donate_argnums=0)
    self._act = jax.jit(functools.partial(cql.sample_actions, config=config))

  def _images(self, rows: int) -> np.ndarray:
    return np.zeros((rows, self.IMAGE_SIZE, self.IMAGE_SIZE, 3), np.uint8)

  def _states(self, features) -> np.ndarray:
    return ((features - self.mean) / self.std).astype(np.float32)

  def _batch(self, data: Transitions):
    from ptr_jax.types import Batch

    images = self._images(len(data.actions))
    return Batch(images=images, states=self._states(data.features), actions=data.actions,
                 rewards=data.rewards, masks=data.masks, next_images=images,
                 next_states=self._states(data.next_features), tasks=data.tasks)

  def update(self, batch: Transitions) -> float:
    self.state, metrics = self._update(self.state, self._batch(batch))
    return metrics["critic_loss"]

  def act(self, features, tasks) -> np.ndarray:
    return np.array(self._act(self.state, self._images(len(features)), self._states(features),
                              tasks))

  def score(self, heldout: list[Transitions], action_mse: float) -> dict[str, float]:
    """The table's CQL selection score, the mean over held-out demos of Spearman's rho between
    min_i Q_i(s_t, a_t) and t, and how often the critic values the demonstrated action above
    the actor's and above itself with the gripper flipped (on all steps and on the approach),
    how often its gradient at the actor's action points toward the demonstrated one
    (`ptr_jax.selection`), and its mean
    min_i Q_i(s_t, a_t) over those demos' steps (heldout_q_demo); under "curves", per demo,
    Q at the demonstrated and at the actor's actions and the demo's discounted return, for
    comparing selection rules offline (`benchmarks/selection_rules.py`)."""
    from ptr_jax import selection_measures as selection

    del action_mse
    batches = [self._batch(t) for t in heldout]
    measured = selection.heldout_measures(self.state, batches, agent_config=self.config,
                                          measures=("action",) + selection.Q_MEASURES)
    return {"selection_score": selection.selection_score(measured["q"])[0],
            "heldout_q_demo": float(np.mean(np.concatenate(measured["q"]))),
            **selection.critic_shares(measured, [batch.actions for batch in batches]),
            "curves": {"q_demo": measured["q"], "q_actor": measured["q_actor"],
                       "return": [discounted_returns(t, self.config.discount) for t in heldout]}}


def discounted_returns(demo: Transitions, discount: float) -> np.ndarray:
  """(T,) G_t = r_t + discount * mask_t * G_{t+1} along one demo (its last step is terminal):
  the value a valid Q(s_t, a_t) estimates on a demonstration that succeeds."""
  returns, future = np.zeros(len(demo.rewards)), 0.0
  for t in reversed(range(len(demo.rewards))):
    future = returns[t] = demo.rewards[t] + discount * demo.masks[t] * future
  return returns


LEARNERS = {"bc": MSEPolicy, "cql": CQLAgent}


def fit(phases, seed: int, measure):
  """Trains a --learner on `phases`, [(sources, fractions, steps)] with sources a list of
  `Transitions` and each batch drawn from them in the given fractions, calling
  measure(learner, step) at --checkpoints evenly spaced steps of the last phase. The inputs are
  standardised by the last phase's sources. Returns the last training loss."""
  last_sources = phases[-1][0]
  learner = LEARNERS[FLAGS.learner](Transitions.concat(last_sources), seed)
  rng = np.random.default_rng(seed)
  last_steps = phases[-1][2]
  measured_at = {round(k * last_steps / FLAGS.checkpoints) for k in range(1, FLAGS.checkpoints + 1)}
  loss = float("nan")
  for phase, (sources, fractions, steps) in enumerate(phases):
    counts = np.diff(np.round(np.cumsum([0.0, *fractions]) * FLAGS.batch_size)).astype(int)
    for step in range(1, steps + 1):
      picks = [source.take(rng.integers(0, len(source.actions), count))
               for source, count in zip(sources, counts)]
      loss = learner.update(Transitions.concat(picks))
      if phase == len(phases) - 1 and step in measured_at:
        measure(learner, step)
  return float(loss)


def _cm(metres):
  return None if metres is None else round(100 * metres, 2)


def act(learner, encode, images, states, object_poses):
  """The probe's policy_fn for `evaluation.evaluate(..., privileged=True)`; encode(states,
  object_poses) gives the learner's (features, tasks)."""
  del images
  from envs import demonstrator
  from ptr_jax.types import ActionBounds

  actions = learner.act(*encode(states, object_poses))
  if FLAGS.hold_vertical:
    rule = np.clip(-states[:, 3:5], -demonstrator.MAX_TURN, demonstrator.MAX_TURN)
    actions[:, 3:5] = ActionBounds().normalize(np.pad(rule, ((0, 0), (3, 2))))[:, 3:5]
  return actions


def _trained_on(row) -> str:
  if row["training"] == "target":
    return "target demos"
  mixed = f"{row['prior_demos']} prior + target demos (tau {row['tau']})"
  if row["training"] == "finetune":
    return f"{row['prior_demos']} prior demos ({row['pretrain_steps']} steps), then " + mixed
  return mixed


def selection_summary(rows) -> list[dict]:
  """Per policy (demos, training, seed) measured at several checkpoints: the checkpoint its
  selection score picks, that checkpoint's success and the best one's, and Spearman's rho over
  the checkpoints between the score and the success rate and between the score and the first
  object's placement rate (issue 5's question: does the score predict success?)."""
  from ptr_jax import selection_measures as selection

  summaries = []
  for key, group in itertools.groupby(rows, lambda r: (r["demos"], r["training"], r["seed"])):
    group = list(group)
    scores = [r["selection_score"] for r in group]
    picked = group[int(np.argmax(scores))]
    summaries.append({
        "demos": key[0], "training": key[1], "seed": key[2], "checkpoints": len(group),
        "selected_step": picked["step"], "selected_success": picked["success_rate"],
        "best_success": max(r["success_rate"] for r in group),
        "rho_score_success": selection.spearman(scores, [r["success_rate"] for r in group]),
        "rho_score_first_placed": selection.spearman(
            scores, [r["placed_rates"][0] for r in group])})
  return summaries


def main(argv):
  del argv
  from benchmarks.common import markdown_table, write_json
  from envs import evaluation, suites

  suite = suites.get_suite(FLAGS.suite)
  task = FLAGS.task or suite.target_tasks[0]
  setup = suite.setup(task)
  spec = suite.target if task in suite.target_tasks else suite.prior
  counts = sorted(int(n) for n in FLAGS.demos)
  if counts[0] < 1:
    raise app.UsageError(f"--demos must be positive, got {FLAGS.demos}")
  if FLAGS.agent_override and FLAGS.learner != "cql":
    raise app.UsageError("--agent_override sets the CQL agent's config: it needs --learner=cql")
  if FLAGS.prior and FLAGS.features == "objects":
    raise app.UsageError("--prior needs --features=slots or proprio: the objects layout differs "
                         "between the suite's setups")
  if FLAGS.prior_per_setup < 0:
    raise app.UsageError(f"--prior_per_setup must be >= 0, got {FLAGS.prior_per_setup}")
  if not 0.0 <= FLAGS.tau < 1.0:
    raise app.UsageError(f"--tau must be in [0, 1), got {FLAGS.tau}")
  if FLAGS.pretrain_steps < 0 or (FLAGS.pretrain_steps and not FLAGS.prior):
    raise app.UsageError(f"--pretrain_steps must be >= 0 and needs --prior, got "
                         f"{FLAGS.pretrain_steps}")
  if not 1 <= FLAGS.checkpoints <= FLAGS.train_steps:
    raise app.UsageError(f"--checkpoints must be in [1, --train_steps], got {FLAGS.checkpoints}")
  train_features, train_labels, _ = record(spec, setup, counts[-1], FLAGS.data_seed)
  heldout_features, heldout_labels, (demo_offset, demo_height) = record(
      spec, setup, FLAGS.heldout_demos, FLAGS.data_seed + 1)
  trainings = ["target"] if FLAGS.target_rows or not FLAGS.prior else []
  # Without --prior the task input is empty for BC (the probe's single-task policy) and a
  # one-entry vocabulary for CQL (whose networks always read a task).
  task_row = np.ones(1 if FLAGS.learner == "cql" else 0, np.float32)
  if FLAGS.prior:
    trainings.append("finetune" if FLAGS.pretrain_steps else "joint")
    from ptr_jax.data.vocab import TaskVocabulary

    tasks = TaskVocabulary(tuple(dict.fromkeys(suite.prior_tasks + suite.target_tasks + (task,))))
    prior_features, prior_labels, prior_tasks = record_prior(
        suite, FLAGS.prior_per_setup or suite.prior.episodes_per_setup, FLAGS.data_seed)
    prior = transitions(prior_features, prior_labels,
                        [one_hot_task(name, tasks) for name in prior_tasks])
    task_row = one_hot_task(task, tasks)
  heldout = [transitions([x], [label], [task_row])
             for x, label in zip(heldout_features, heldout_labels)]
  heldout_all, split_at = Transitions.concat(heldout), np.cumsum([len(x) for x in heldout_features])

  def encode(states, poses):
    features = scene_features(setup, states, poses, FLAGS.features)
    return features, np.broadcast_to(task_row, (len(features), len(task_row)))

  rows = []
  for count, training, seed in itertools.product(counts, trainings,
                                                 [int(s) for s in FLAGS.train_seeds]):
    target = transitions(train_features[:count], train_labels[:count], [task_row] * count)
    phases = ([([target], [1.0], FLAGS.train_steps)] if training == "target" else
              [([prior], [1.0], FLAGS.pretrain_steps)] * (training == "finetune")
              + [([prior, target], [FLAGS.tau, 1.0 - FLAGS.tau], FLAGS.train_steps)])
    start = time.perf_counter()

    def measure(learner, step, count=count, training=training, seed=seed):
      # As the table's selection: per trajectory, the mean over steps of each dimension's error.
      errors = (learner.act(heldout_all.features, heldout_all.tasks) - heldout_all.actions) ** 2
      per_dim = np.mean([e.mean(0) for e in np.split(errors, split_at[:-1])], axis=0)
      name = f"{training}_demos{count}_seed{seed}_step{step}"
      result = evaluation.evaluate(
          functools.partial(act, learner, encode),
          suite=suite, task=task, num_episodes=FLAGS.episodes, seed=FLAGS.eval_seed,
          image_size=None, batch_size=FLAGS.episodes, privileged=True,
          max_steps=FLAGS.max_steps or None,
          video_dir=os.path.join(FLAGS.video_dir, name) if FLAGS.video_dir else None,
          progress=False)
      low, high = result.interval
      scores = learner.score(heldout, float(per_dim.mean()))
      curves = scores.pop("curves", {})
      rows.append({
          "suite": FLAGS.suite, "task": task, "learner": FLAGS.learner,
          "agent_override": list(FLAGS.agent_override),
          "learning_rate": FLAGS.learning_rate if FLAGS.learner == "bc" else None,
          "features": FLAGS.features,
          "hold_vertical": FLAGS.hold_vertical, "demo_config": list(FLAGS.demo_config),
          "demos": count, "training": training,
          "tau": FLAGS.tau if training != "target" else None,
          "prior_demos": len(prior_labels) if training != "target" else 0,
          "pretrain_steps": FLAGS.pretrain_steps if training == "finetune" else 0,
          "steps": FLAGS.train_steps, "step": step, "seed": seed,
          "heldout_mse": round(float(per_dim.mean()), 4),
          "heldout_mse_per_dim": [round(float(e), 4) for e in per_dim],
          **{name: None if value is None else round(value, 4)
             for name, value in scores.items()},
          "first_close_offset_cm": _cm(result.median_first_close_offset),
          "first_close_height_cm": _cm(result.median_first_close_height),
          "first_close_step": result.median_first_close_step,
          "closed_fraction": result.closed_fraction, "lift_rate": result.lift_rate,
          "placed_rates": result.placed_rates, "swapped_rate": result.swapped_rate,
          "demos_first_close_offset_cm": _cm(demo_offset),
          "demos_first_close_height_cm": _cm(demo_height),
          "success_rate": result.success_rate, "episodes": result.num_episodes,
          "ci95": [round(low, 3), round(high, 3)],
          "seconds": round(time.perf_counter() - start, 1)})
      print(rows[-1], flush=True)
      rows[-1]["heldout_curves"] = {name: [np.round(np.asarray(curve, np.float64), 3).tolist()
                                           for curve in values]
                                    for name, values in curves.items()}

    train_loss = fit(phases, seed, measure)
    for row in rows:
      if (row["demos"], row["training"], row["seed"]) == (count, training, seed):
        row["train_loss"] = round(train_loss, 4)
  print(f"{task}; learner {FLAGS.learner}; features {FLAGS.features}; hold_vertical "
        f"{FLAGS.hold_vertical}; demonstrator overrides {list(FLAGS.demo_config)}; the held-out "
        f"demos close {rows[0]['demos_first_close_offset_cm']} cm from the object and "
        f"{rows[0]['demos_first_close_height_cm']} cm above it (medians)")
  print(markdown_table(
      ["demos", "trained on", "seed", "step", "final train loss", "held-out MSE", "gripper MSE",
       "selection score",
       "critic prefers demo (to its gripper flipped; on the approach; pulls to it)",
       "first close offset / height (cm)", "lifted", "placed (per object; swapped)", "success",
       "Wilson 95%"],
      [(r["demos"], _trained_on(r), r["seed"], r["step"], r["train_loss"], r["heldout_mse"],
        r["heldout_mse_per_dim"][6], r["selection_score"],
        f"{r.get('critic_prefers_demo', 'n/a')} ({r.get('critic_prefers_demo_gripper', 'n/a')}; "
        f"{r.get('critic_prefers_demo_gripper_approach', 'n/a')}; "
        f"{r.get('critic_pulls_to_demo', 'n/a')})",
        f"{r['first_close_offset_cm']} / {r['first_close_height_cm']}",
        f"{r['lift_rate']:.0%}", " / ".join(f"{rate:.0%}" for rate in r["placed_rates"])
        + (f"; {r['swapped_rate']:.0%}" if len(r["placed_rates"]) > 1 else ""),
        f"{r['success_rate']:.0%} of {r['episodes']}",
        f"[{r['ci95'][0]:.2f}, {r['ci95'][1]:.2f}]") for r in rows]))
  if FLAGS.checkpoints > 1:
    print(markdown_table(
        ["demos", "training", "seed", "checkpoints", "selected step", "its success",
         "best success", "rho(score, success)", "rho(score, first object placed)"],
        [(s["demos"], s["training"], s["seed"], s["checkpoints"], s["selected_step"],
          f"{s['selected_success']:.0%}", f"{s['best_success']:.0%}",
          f"{s['rho_score_success']:.2f}", f"{s['rho_score_first_placed']:.2f}")
         for s in selection_summary(rows)]))
  write_json(FLAGS.json_rows, rows, indent=None)  # the held-out curves make the rows bulky


if __name__ == "__main__":
  app.run(main)
