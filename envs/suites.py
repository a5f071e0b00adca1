"""The four PTR simulation suites: a pre-training ("prior") and a target dataset each, never
overlapping, and the tasks evaluated.

  bin_sort                     the paper's simulated experiment (App. A.2): pre-train on single
                               pick-and-place of every object into either bin in six domains, the
                               two target objects never in one scene; target = 5 bin-sort demos.
  bin_sort_100                 bin_sort with 100 target demos (its own target dataset, the same
                               prior): with these data BC on the true state completes the
                               target in 2 of 150 episodes (50 target demos: 1; 5 or 25: none;
                               BENCHMARKS.md).
  retarget                     a known object into a container (the pot) never seen in
                               pre-training; 20 demos.
  heldout_domain_known_task    a pre-training task in the held-out domain; 15 demos.
  heldout_domain_new_tasks     4 tasks on two objects absent from pre-training, in the held-out
                               domain; 10 demos each.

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
PICK_PLACE_MAX_STEPS = 60          # demonstrations longer than this are dropped; eval limit too
BIN_SORT_MAX_STEPS = 80            # "sorted into their bins in one 80-step episode"
BINS = ("left bin", "right bin")


@dataclasses.dataclass(frozen=True)
class DatasetSpec:
  """A dataset: `episodes_per_setup` successful demonstrations of each setup (full size), or for
  the smoke size one demonstration each of up to `smoke_setups` evenly spaced setups."""

  name: str
  setups: tuple[tasks_lib.TaskSetup, ...]
  episodes_per_setup: int
  max_steps: int
  smoke_setups: int = 4

  def sized_setups(self, size: str) -> list[tuple[tasks_lib.TaskSetup, int]]:
    """[(setup, number of episodes)] for size "smoke" or "full"."""
    if size not in SIZES:
      raise ValueError(f"size must be one of {SIZES}, got {size!r}")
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
    raise ValueError(f"task {task!r} is not in suite {self.name!r}; target tasks: "
                     f"{list(self.target_tasks)}")

  def max_steps(self, task: str) -> int:
    """Evaluation step limit: about 1.5x a pick-and-place demonstration (30-40 steps), and the
    paper's 80 steps for bin-sort."""
    return BIN_SORT_MAX_STEPS if self.setup(task).task.kind == "bin_sort" else PICK_PLACE_MAX_STEPS


def _distractor(task: tasks_lib.Task, domain: str, salt: str,
                excluded: frozenset[str] = frozenset()) -> tuple[str, ...]:
  """One graspable distractor, fixed per (task, domain): never a task object or an excluded one."""
  allowed = sorted(set(scene_lib.OBJECTS) - set(task.objects) - excluded)
  return (allowed[tasks_lib.stable_seed(salt, task.instruction, domain) % len(allowed)],)


def _single_pick_place_prior(name: str, objects, excluded_pairs=(), excluded_objects=()):
  """Every object into either bin in every training domain, one distractor per setup; the
  distractor never completes an excluded pair and is never an excluded object."""
  setups = []
  for domain in scene_lib.TRAIN_DOMAINS:
    for obj in objects:
      for container in BINS:
        task = tasks_lib.pick_place(obj, container)
        excluded = set(excluded_objects)
        for a, b in excluded_pairs:
          if obj == a:
            excluded.add(b)
          elif obj == b:
            excluded.add(a)
        setups.append(tasks_lib.TaskSetup(task, domain,
                                          _distractor(task, domain, name, frozenset(excluded))))
  return DatasetSpec(name, tuple(setups), episodes_per_setup=10, max_steps=PICK_PLACE_MAX_STEPS)


BIN_SORT_OBJECTS = ("red cube", "blue capsule")
BIN_SORT_100_DEMOS = 100
RETARGET_TASK = tasks_lib.pick_place("green ball", "pot")
KNOWN_TASK = tasks_lib.pick_place("white brick", "left bin")
NEW_OBJECTS = ("pink l-block", "brown t-block")
TARGET_DOMAIN = "simkitchen1"
HELD_OUT_DOMAIN = scene_lib.HELD_OUT_DOMAINS[0]


def _build_suites() -> dict[str, Suite]:
  all_objects = tuple(scene_lib.OBJECTS)
  prior_all = _single_pick_place_prior("ptr_sim_prior_all", all_objects)
  prior_bin_sort = _single_pick_place_prior("ptr_sim_prior_bin_sort", all_objects,
                                            excluded_pairs=(BIN_SORT_OBJECTS,))
  known_objects = tuple(o for o in all_objects if o not in NEW_OBJECTS)
  prior_known = _single_pick_place_prior("ptr_sim_prior_known_objects", known_objects,
                                         excluded_objects=NEW_OBJECTS)
  def target(name, tasks, domain, demos, max_steps=PICK_PLACE_MAX_STEPS, smoke_setups=1,
             excluded=frozenset()):
    """The target set: `demos` demonstrations of each task in `domain`, one distractor each."""
    setups = tuple(tasks_lib.TaskSetup(task, domain, _distractor(task, domain, "target", excluded))
                   for task in tasks)
    return DatasetSpec(name, setups, episodes_per_setup=demos, max_steps=max_steps,
                       smoke_setups=smoke_setups)

  new_tasks = [tasks_lib.pick_place(obj, container) for obj in NEW_OBJECTS for container in BINS]
  suites = [
      Suite("bin_sort", "two objects never seen together, one into each bin in one episode",
            prior_bin_sort,
            target("ptr_sim_bin_sort_target", [tasks_lib.bin_sort(*BIN_SORT_OBJECTS)],
                   TARGET_DOMAIN, 5, max_steps=BIN_SORT_MAX_STEPS)),
      Suite("bin_sort_100", "bin_sort with 100 target demos instead of the paper's 5",
            prior_bin_sort,
            target("ptr_sim_bin_sort_100_target", [tasks_lib.bin_sort(*BIN_SORT_OBJECTS)],
                   TARGET_DOMAIN, BIN_SORT_100_DEMOS, max_steps=BIN_SORT_MAX_STEPS)),
      Suite("retarget", "a known object into a container never seen in pre-training",
            prior_all, target("ptr_sim_retarget_target", [RETARGET_TASK], TARGET_DOMAIN, 20)),
      Suite("heldout_domain_known_task", "a pre-training task in the held-out domain",
            prior_all,
            target("ptr_sim_heldout_known_target", [KNOWN_TASK], HELD_OUT_DOMAIN, 15)),
      Suite("heldout_domain_new_tasks", "four tasks on unseen objects in the held-out domain",
            prior_known,
            target("ptr_sim_heldout_new_target", new_tasks, HELD_OUT_DOMAIN, 10, smoke_setups=2,
                   excluded=frozenset(NEW_OBJECTS))),
  ]
  return {suite.name: suite for suite in suites}


SUITES: dict[str, Suite] = _build_suites()


def get_suite(name: str) -> Suite:
  """The suite called `name` (one of SUITES)."""
  if name not in SUITES:
    raise ValueError(f"unknown suite {name!r}; known: {sorted(SUITES)}")
  return SUITES[name]
