r"""Can the simulated demonstrations be imitated at all? Behaviour cloning from the true state.

  python -m benchmarks.state_bc --demos=5,25,100          # the bin-sort target task
  python -m benchmarks.state_bc --task="put the red cube in the left bin" --demos=10,100
  python -m benchmarks.state_bc --demos=100 --hold_vertical
  python -m benchmarks.state_bc --demos=100 --demo_config=pause_probability=0
  python -m benchmarks.state_bc --demos=5 --features=slots --prior   # + the table's prior data

A probe of the data, not a method of the table: an MLP policy trained by MSE on privileged
features instead of images, i.e. BC with perception solved. features=objects: the 7-D EEF state,
every object's position, offset from the EEF and quaternion, and the task's containers' centres
relative to the EEF (what the scripted demonstrator reads); features=slots: the same in a layout
shared by every setup of the suite (the task's objects in order, then its distractors, and its
containers, each slot padded and flagged when empty); features=proprio: the 7-D state alone (a
policy blind to the scene). With --prior (features slots or proprio) each number of demos and
seed is trained twice: on the target task's demos alone, and jointly with the suite's
pre-training data (the table's, unrendered), each batch a fraction --tau prior, the input
carrying a one-hot task id: BC joint with perception solved, which says what the prior data can
give a policy at all (--prior_per_setup records more of it than the table has). If such a policy
succeeds where the image policies of the table fail, their failure lies in learning to see; if
it fails too, single-step imitation of these demonstrations fails at that number of demos
whatever the perception. The MSEs are the table's (mean over the action dimensions of
normalised actions, per held-out trajectory), and the first grasp's measures the evaluation's
(EvalResult: how far from the object, horizontally and vertically, the gripper first closes, how
often the object is lifted, and how often each object is placed).

For each number of demos N and each seed: records N demonstrations of the task without rendering
(the first are the table's own demos of it: the same dataset, setup and generation seed as
launch.generate_data; 5 for the bin-sort target, 10 per domain for a pre-training task), trains
the MLP on them (normalised actions, as the learner sees them), measures its action MSE on the
held-out demos (generation seed + 1, as the table's selection), and evaluates its deterministic
action on the task's evaluation initial states (the table's, C back end). Prints a markdown
table; --json_rows writes the rows.
"""

from __future__ import annotations

import functools
import itertools
import os
import time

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
flags.DEFINE_integer("prior_per_setup", 0, "With --prior: demos per pre-training setup (0: "
                     "the table's, the suite's episodes_per_setup; more are recorded beyond it).")
flags.DEFINE_float("tau", 0.9, "With --prior: the prior's share of each batch (the table's tau).")
flags.DEFINE_bool("hold_vertical", False,
                  "Replace the policy's roll and pitch commands by the demonstrator's rule (turn "
                  "back to vertical): what their drift costs.")
flags.DEFINE_multi_string(
    "demo_config", [], "An override NAME=VALUE of the scripted demonstrator's variation "
    "(envs.demonstrator.DemoConfig; repeat the flag for more), e.g. pause_probability=0 or "
    "speed=(1.0,1.0): which of it makes the demonstrations hard to imitate. Training and "
    "held-out demos both use them (then they are no longer the table's).")
flags.DEFINE_integer("heldout_demos", 20, "Held-out demonstrations for the action MSE.")
flags.DEFINE_integer("train_steps", 5000, "Training steps per policy.")
flags.DEFINE_integer("batch_size", 256, "Training batch size.")
flags.DEFINE_list("hidden", ["256", "256", "256"], "MLP hidden widths.")
flags.DEFINE_float("learning_rate", 1e-3, "Adam learning rate.")
flags.DEFINE_list("train_seeds", ["0", "1", "2"],
                  "Training seeds (initialisation and batch order).")
flags.DEFINE_integer("episodes", 50, "Evaluation episodes per seed.")
flags.DEFINE_integer("data_seed", 0, "Generation seed of the training demos (the table's: 0).")
flags.DEFINE_integer("eval_seed", 0, "Seed of the evaluation initial states (the table's: 0).")
flags.DEFINE_integer("workers", 2, "Processes recording demonstrations.")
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
  Returns (features per step, normalised actions), each a list over demos, and the demos' median
  first-close offset and height [m] (EvalResult's: where the demonstrator closes)."""
  from envs import evaluation, generation

  jobs = [job for job in generation.dataset_jobs(spec, "full") if job.setup == setup]
  jobs += [generation.EpisodeJob(spec.name + "_extra", i, setup, spec.max_steps)
           for i in range(max(0, count - len(jobs)))]
  results = _record(jobs[:count], seed, spec.name)
  at_close = []
  for _, r, _ in results:
    first = np.argmax(r.actions[:, 6] < evaluation.CLOSE_COMMAND)
    at_close.append((evaluation.close_offset(r.states[first], r.object_poses[first]),
                     evaluation.close_height(r.states[first], r.object_poses[first])))
  return (*_training_pairs(results), tuple(float(m) for m in np.median(at_close, axis=0)))


def record_prior(suite, per_setup: int, seed: int):
  """`per_setup` pre-training demos of each of the suite's prior setups (unrendered): the
  table's first (its data for seed 0, `episodes_per_setup` of each), then more under another
  dataset name. Returns (features per step, normalised actions, task instruction), each a list
  over demos."""
  from envs import generation

  spec = suite.prior
  jobs = [job for job in generation.dataset_jobs(spec, "full")
          if job.index % spec.episodes_per_setup < per_setup]
  jobs += [generation.EpisodeJob(spec.name + "_prior_extra", i, setup, spec.max_steps)
           for i, setup in enumerate(setup for setup in spec.setups
                                     for _ in range(per_setup - spec.episodes_per_setup))]
  results = _record(jobs, seed, spec.name)
  return (*_training_pairs(results), [job.setup.task.instruction for job, _, _ in results])


def _record(jobs, seed: int, description: str):
  from envs import generation

  return generation.record_jobs(jobs, seed=seed, image_size=None, workers=FLAGS.workers,
                                description=f"{description} seed {seed}",
                                demo_config=demo_config(FLAGS.demo_config))


def _training_pairs(results):
  """Each recording's features (with its own setup) and normalised actions."""
  from ptr_jax.types import ActionBounds

  bounds = ActionBounds()
  return ([scene_features(job.setup, r.states, r.object_poses, FLAGS.features)
           for job, r, _ in results], [bounds.normalize(r.actions) for _, r, _ in results])


def one_hot_task(inputs, task: str, vocab) -> np.ndarray:
  """inputs (N, F) with `task`'s one-hot id in the TaskVocabulary `vocab` appended."""
  return np.concatenate([inputs, vocab.one_hot(np.full(len(inputs), vocab.id(task)))], axis=1)


def train(sources, fractions, seed: int):
  """An MLP fitted by MSE on `sources`, [(inputs (N, F), actions (N, 7))], each batch drawn from
  them in the given fractions: returns predict(features (N, F)) -> actions (N, 7) in [-1, 1]
  and the final training MSE."""
  import flax.linen as nn
  import jax
  import jax.numpy as jnp
  import optax

  # Standardised inputs, but no feature is scaled up by more than 1 / MIN_SPREAD: roll and pitch
  # (held at 0 by the demonstrator) or a resting object's quaternion barely vary in the demos,
  # and dividing by their spread would turn an evaluation's small deviation into a huge input.
  inputs = np.concatenate([x for x, _ in sources])
  mean, std = inputs.mean(0), np.maximum(inputs.std(0), MIN_SPREAD)
  counts = np.diff(np.round(np.cumsum([0.0, *fractions]) * FLAGS.batch_size)).astype(int)
  hidden = [int(h) for h in FLAGS.hidden]

  class MLP(nn.Module):
    @nn.compact
    def __call__(self, x):
      x = (x - mean) / std
      for width in hidden:
        x = nn.relu(nn.Dense(width)(x))
      return jnp.tanh(nn.Dense(sources[0][1].shape[1])(x))

  model = MLP()
  rng = np.random.default_rng(seed)
  params = model.init(jax.random.PRNGKey(seed), inputs[:1])
  optimizer = optax.adam(FLAGS.learning_rate)
  opt_state = optimizer.init(params)

  @jax.jit
  def step(params, opt_state, x, y):
    loss, grads = jax.value_and_grad(
        lambda p: jnp.mean((model.apply(p, x) - y) ** 2))(params)
    updates, opt_state = optimizer.update(grads, opt_state)
    return optax.apply_updates(params, updates), opt_state, loss

  for _ in range(FLAGS.train_steps):
    picks = [(x[rows], y[rows]) for (x, y), count in zip(sources, counts)
             for rows in [rng.integers(0, len(x), count)]]
    params, opt_state, loss = step(params, opt_state, np.concatenate([x for x, _ in picks]),
                                   np.concatenate([y for _, y in picks]))
  predict = jax.jit(functools.partial(model.apply, params))
  return lambda x: np.array(predict(np.asarray(x, np.float32))), float(loss)


def _cm(metres):
  return None if metres is None else round(100 * metres, 2)


def act(predict, encode, images, states, object_poses):
  """The probe's policy_fn for `evaluation.evaluate(..., privileged=True)`; encode(states,
  object_poses) gives the policy's input."""
  del images
  from envs import demonstrator
  from ptr_jax.types import ActionBounds

  actions = predict(encode(states, object_poses))
  if FLAGS.hold_vertical:
    rule = np.clip(-states[:, 3:5], -demonstrator.MAX_TURN, demonstrator.MAX_TURN)
    actions[:, 3:5] = ActionBounds().normalize(np.pad(rule, ((0, 0), (3, 2))))[:, 3:5]
  return actions


def _trained_on(row) -> str:
  if row["training"] == "target":
    return "target demos"
  return f"{row['prior_demos']} prior + target demos (tau {row['tau']})"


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
  if FLAGS.prior and FLAGS.features == "objects":
    raise app.UsageError("--prior needs --features=slots or proprio: the objects layout differs "
                         "between the suite's setups")
  if FLAGS.prior_per_setup < 0:
    raise app.UsageError(f"--prior_per_setup must be >= 0, got {FLAGS.prior_per_setup}")
  if not 0.0 <= FLAGS.tau < 1.0:
    raise app.UsageError(f"--tau must be in [0, 1), got {FLAGS.tau}")
  train_inputs, train_actions, _ = record(spec, setup, counts[-1], FLAGS.data_seed)
  heldout_inputs, heldout_actions, (demo_offset, demo_height) = record(
      spec, setup, FLAGS.heldout_demos, FLAGS.data_seed + 1)
  trainings = ["target"]
  encode = functools.partial(scene_features, setup, kind=FLAGS.features)
  if FLAGS.prior:
    trainings.append("joint")
    from ptr_jax.data.vocab import TaskVocabulary

    tasks = TaskVocabulary(tuple(dict.fromkeys(suite.prior_tasks + suite.target_tasks + (task,))))
    prior_inputs, prior_actions, prior_tasks = record_prior(
        suite, FLAGS.prior_per_setup or suite.prior.episodes_per_setup, FLAGS.data_seed)
    prior = (np.concatenate([one_hot_task(x, name, tasks)
                             for x, name in zip(prior_inputs, prior_tasks)]),
             np.concatenate(prior_actions))
    train_inputs = [one_hot_task(x, task, tasks) for x in train_inputs]
    heldout_inputs = [one_hot_task(x, task, tasks) for x in heldout_inputs]

    def encode(states, poses):
      return one_hot_task(scene_features(setup, states, poses, FLAGS.features), task, tasks)
  rows = []
  for count, training, seed in itertools.product(counts, trainings,
                                                 [int(s) for s in FLAGS.train_seeds]):
    target = (np.concatenate(train_inputs[:count]), np.concatenate(train_actions[:count]))
    sources, fractions = ([target], [1.0]) if training == "target" else (
        [prior, target], [FLAGS.tau, 1.0 - FLAGS.tau])
    start = time.perf_counter()
    predict, train_mse = train(sources, fractions, seed)
    # As the table's selection: per trajectory, the mean over steps of each dimension's error.
    per_dim = np.mean([((predict(x) - y) ** 2).mean(0)
                       for x, y in zip(heldout_inputs, heldout_actions)], axis=0)
    result = evaluation.evaluate(
        functools.partial(act, predict, encode),
        suite=suite, task=task, num_episodes=FLAGS.episodes, seed=FLAGS.eval_seed,
        image_size=None, batch_size=FLAGS.episodes, privileged=True,
        video_dir=os.path.join(FLAGS.video_dir, f"{training}_demos{count}_seed{seed}")
        if FLAGS.video_dir else None, progress=False)
    low, high = result.interval
    rows.append({
        "task": task, "features": FLAGS.features, "hold_vertical": FLAGS.hold_vertical,
        "demo_config": list(FLAGS.demo_config), "demos": count, "training": training,
        "tau": FLAGS.tau if training == "joint" else None,
        "prior_demos": len(prior_actions) if training == "joint" else 0,
        "steps": FLAGS.train_steps,
        "seed": seed, "train_mse": round(train_mse, 4),
        "heldout_mse": round(float(per_dim.mean()), 4),
        "heldout_mse_per_dim": [round(float(e), 4) for e in per_dim],
        "first_close_offset_cm": _cm(result.median_first_close_offset),
        "first_close_height_cm": _cm(result.median_first_close_height),
        "closed_fraction": result.closed_fraction, "lift_rate": result.lift_rate,
        "placed_rates": result.placed_rates,
        "demos_first_close_offset_cm": _cm(demo_offset),
        "demos_first_close_height_cm": _cm(demo_height),
        "success_rate": result.success_rate, "episodes": result.num_episodes,
        "ci95": [round(low, 3), round(high, 3)],
        "seconds": round(time.perf_counter() - start, 1)})
    print(rows[-1], flush=True)
  print(f"{task}; features {FLAGS.features}; hold_vertical {FLAGS.hold_vertical}; demonstrator "
        f"overrides {list(FLAGS.demo_config)}; the held-out demos close "
        f"{rows[0]['demos_first_close_offset_cm']} cm from the object and "
        f"{rows[0]['demos_first_close_height_cm']} cm above it (medians)")
  print(markdown_table(
      ["demos", "trained on", "seed", "train MSE", "held-out MSE", "gripper MSE",
       "first close offset / height (cm)", "lifted", "placed (per object)", "success",
       "Wilson 95%"],
      [(r["demos"], _trained_on(r), r["seed"], r["train_mse"], r["heldout_mse"],
        r["heldout_mse_per_dim"][6],
        f"{r['first_close_offset_cm']} / {r['first_close_height_cm']}",
        f"{r['lift_rate']:.0%}", " / ".join(f"{rate:.0%}" for rate in r["placed_rates"]),
        f"{r['success_rate']:.0%} of {r['episodes']}",
        f"[{r['ci95'][0]:.2f}, {r['ci95'][1]:.2f}]") for r in rows]))
  write_json(FLAGS.json_rows, rows)


if __name__ == "__main__":
  app.run(main)
