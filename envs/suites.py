"""The PTR simulation suites of scene version 4: one pre-training ("prior") dataset, shared, and a
target dataset per suite, never overlapping.

  bin_sort       the paper's simulated experiment (App. A.2): two objects, one into each bin in
                 one episode; 5 target demos of "put the red cube in the left bin and the blue
                 cylinder in the right bin" in simkitchen1 (calibrated: BC finetune 20%, BC
                 target-only 5%, docs/simulator.md measurement 19).
  bin_sort_100   the same target task with 100 demos (its own dataset): the reference above the
                 paper's regime, for calibrating the benchmark.
  pick_place     a single pick-and-place ("put the red cube in the left bin") in the held-out
                 domain simkitchen7, 100 demos: the learnability check of the scene (BC from
                 100 demos must succeed in >= 80% of episodes).
  pick_place_10  the same task from 10 demos (its own dataset; BC: 10-50%).

The prior, as the paper's: 13 tasks in the six training domains, 252 demonstrations each (42 per
domain): every object into either bin (10 single-object sorts, each scene holding one distractor
besides the task's object) and three two-object sorts of the three other objects. No prior scene
ever holds the target pair (tested), so the target's compound behaviour is never demonstrated;
each of its objects is, alone. (A prior whose sorts held one target object each put BC finetune
at 41%, above the benchmark's 3-20%: measurement 18.)

Task names are instruction strings ("put the red cube in the left bin"). Datasets with the same
name are identical (the demonstrations' seeds derive from the dataset name), so suites that share
a prior share its data.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from envs import scene as scene_lib
from envs import tasks as tasks_lib

SIZES = ("smoke", "full")
# Demonstrations longer than these are dropped, and they are the evaluation limits too.
PICK_PLACE_MAX_STEPS = 40
BIN_SORT_MAX_STEPS = 100
BINS = scene_lib.BINS

TARGET_PAIR = ("red cube", "blue cylinder")            # left bin, right bin
PRIOR_SORTS = (("green nut", "yellow block"), ("white brick", "green nut"),
               ("yellow block", "white brick"))      # no target object
PRIOR_DEMOS_PER_SETUP = 42      # x 6 training domains = 252 per task
TARGET_DOMAIN = "simkitchen1"
PICK_PLACE_TASK = tasks_lib.pick_place("red cube", "left bin")
PICK_PLACE_DOMAIN = scene_lib.HELD_OUT_DOMAINS[0]


def horizon(task: tasks_lib.Task) -> int:
  """The step limit of a task's demonstrations and evaluation episodes."""
  return BIN_SORT_MAX_STEPS if task.kind == "bin_sort" else PICK_PLACE_MAX_STEPS


@dataclasses.dataclass(frozen=True)
class DatasetSpec:
  """A dataset: `episodes_per_setup` successful demonstrations of each setup (full size), or for
  the smoke size one demonstration each of up to `smoke_setups` evenly spaced setups; each one
  at most its task's `horizon` long."""

  name: str
  setups: tuple[tasks_lib.TaskSetup, ...]
  episodes_per_setup: int
  smoke_setups: int = 4

  def sized_setups(self, size: str) -> list[tuple[tasks_lib.TaskSetup, int]]:
    """[(setup, number of episodes)] for size "smoke" or "full"."""
    if size not in SIZES:
      raise ValueError(f"unknown dataset size {size!r}; allowed: {list(SIZES)}")
    if size == "full":
      return [(setup, self.episodes_per_setup) for setup in self.setups]
    count = min(self.smoke_setups, len(self.setups))
    picks = np.linspace(0, len(self.setups) - 1, count).round().astype(int)
    return [(self.setups[i], 1) for i in picks]

  @property
  def tasks(self) -> tuple[str, ...]:
    return tuple(dict.fromkeys(s.task.instruction for s in self.setups))

  @property
  def domains(self) -> tuple[str, ...]:
    return tuple(dict.fromkeys(s.domain for s in self.setups))


@dataclasses.dataclass(frozen=True)
class Suite:
  """A PTR experiment in simulation: a prior and a target dataset; tasks are evaluated in their
  target setup (see `setup`) for at most `max_steps(task)` steps."""

  name: str
  description: str
  prior: DatasetSpec
  target: DatasetSpec

  @property
  def prior_tasks(self) -> tuple[str, ...]:
    return self.prior.tasks

  @property
  def target_tasks(self) -> tuple[str, ...]:
    return self.target.tasks

  @property
  def prior_domains(self) -> tuple[str, ...]:
    return self.prior.domains

  @property
  def target_domains(self) -> tuple[str, ...]:
    return self.target.domains

  @property
  def target_demos_per_task(self) -> int:
    return self.target.episodes_per_setup

  def setup(self, task: str) -> tasks_lib.TaskSetup:
    """The evaluation setup of a task: its target setup, else its first prior setup."""
    for setup in self.target.setups + self.prior.setups:
      if setup.task.instruction == task:
        return setup
    raise ValueError(f"unknown task {task!r} for suite {self.name!r}; allowed: "
                     f"{list(self.target_tasks + self.prior_tasks)}")

  def max_steps(self, task: str) -> int:
    """Evaluation step limit: the demonstrations' own (`horizon`)."""
    return horizon(self.setup(task).task)


def _distractor(task: tasks_lib.Task, domain: str, salt: str) -> tuple[str, ...]:
  """One graspable distractor, fixed per (task, domain): never a task object, and never the
  partner that would put the target pair in one scene."""
  excluded = set(task.objects)
  for a, b in (TARGET_PAIR, TARGET_PAIR[::-1]):
    if a in task.objects:
      excluded.add(b)
  allowed = sorted(set(scene_lib.OBJECTS) - excluded)
  return (allowed[tasks_lib.stable_seed(salt, task.instruction, domain) % len(allowed)],)


def prior_tasks() -> list[tasks_lib.Task]:
  """The 13 pre-training tasks: every object into either bin, then the two-object sorts."""
  singles = [tasks_lib.pick_place(obj, container)
             for obj in scene_lib.OBJECTS for container in BINS]
  return singles + [tasks_lib.bin_sort(*pair) for pair in PRIOR_SORTS]


def _prior(name: str) -> DatasetSpec:
  setups = []
  for task in prior_tasks():
    for domain in scene_lib.TRAIN_DOMAINS:
      distractors = _distractor(task, domain, name) if task.kind == "pick_place" else ()
      setups.append(tasks_lib.TaskSetup(task, domain, distractors))
  return DatasetSpec(name, tuple(setups), episodes_per_setup=PRIOR_DEMOS_PER_SETUP,
                     smoke_setups=4)


def _target(name: str, task: tasks_lib.Task, domain: str, demos: int) -> DatasetSpec:
  distractors = _distractor(task, domain, "target") if task.kind == "pick_place" else ()
  return DatasetSpec(name, (tasks_lib.TaskSetup(task, domain, distractors),),
                     episodes_per_setup=demos, smoke_setups=1)


def _build_suites() -> dict[str, Suite]:
  version = f"ptr_sim_v{scene_lib.SCENE_VERSION}"
  # The name seeds the demonstrations: "_apart" (the target objects are sorted apart from each
  # other and from every other object) is the prior that measurement 19 calibrated.
  prior = _prior(f"{version}_prior_apart")
  target_task = tasks_lib.bin_sort(*TARGET_PAIR)
  bin_sort_target = _target(f"{version}_bin_sort_target", target_task, TARGET_DOMAIN, 5)
  suites = [
      Suite("bin_sort", "two objects never seen together, one into each bin in one episode",
            prior, bin_sort_target),
      Suite("bin_sort_100", "bin_sort with 100 target demos instead of the paper's 5", prior,
            _target(f"{version}_bin_sort_100_target", target_task, TARGET_DOMAIN, 100)),
      Suite("pick_place", "a pre-training pick-and-place in the held-out domain, 100 demos",
            prior, _target(f"{version}_pick_place_target", PICK_PLACE_TASK, PICK_PLACE_DOMAIN,
                           100)),
      Suite("pick_place_10", "pick_place from 10 demos", prior,
            _target(f"{version}_pick_place_10_target", PICK_PLACE_TASK, PICK_PLACE_DOMAIN, 10)),
  ]
  return {suite.name: suite for suite in suites}


SUITES: dict[str, Suite] = _build_suites()


def get_suite(name: str) -> Suite:
  """The suite called `name` (one of SUITES)."""
  if name not in SUITES:
    raise ValueError(f"unknown suite {name!r}; allowed: {sorted(SUITES)}")
  return SUITES[name]
