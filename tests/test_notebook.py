"""notebooks/ptr_policy.ipynb runs end to end: its code cells are executed in order, in one
namespace, on a tiny PTR run (pre-train, fine-tune, select) that the test trains itself.

nbformat/nbclient are not dependencies: the notebook is read as JSON and each code cell is
`exec`uted, with the `parameters` cell's values overridden afterwards, as papermill does.
"""

import json
import os
import sys

import matplotlib
import numpy as np
import pytest

from tests.conftest import IMAGE_SIZE, tiny_cql_config
from tests.test_train import BATCH_SIZE, PRIOR_TASKS, TARGET_TASK, episodes

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NOTEBOOK = os.path.join(REPO_ROOT, "notebooks", "ptr_policy.ipynb")
HELDOUT_LENGTH = 9


def read_notebook(path: str = NOTEBOOK) -> list[dict]:
  with open(path, encoding="utf-8") as file:
    return json.load(file)["cells"]


def cell_source(cell: dict) -> str:
  source = cell["source"]
  return source if isinstance(source, str) else "".join(source)


def run_notebook(overrides: dict, path: str = NOTEBOOK) -> dict:
  """Executes the code cells of `path` in order in one namespace; `overrides` are assigned right
  after the cell tagged "parameters". Returns the namespace."""
  namespace = {"__name__": "__main__"}
  overridden = False
  for index, cell in enumerate(read_notebook(path)):
    if cell["cell_type"] != "code":
      continue
    exec(compile(cell_source(cell), f"{path}#cell{index}", "exec"), namespace)  # pylint: disable=exec-used
    if "parameters" in cell["metadata"].get("tags", ()):
      unknown = set(overrides) - set(namespace)
      assert not unknown, f"overrides name no parameter of the notebook: {sorted(unknown)}"
      namespace.update(overrides)
      overridden = True
  assert overridden, "the notebook has no cell tagged 'parameters'"
  return namespace


def train_tiny_ptr_run(tmp_path) -> tuple[str, dict]:
  """A 2-step pre-training and a 4-step fine-tuning (checkpoints at 4 and 6) on toy data whose
  target demos carry the bin-sort instruction, then checkpoint selection; returns the experiment
  workdir and the selection record."""
  import envs
  from experiments.configs import ptr_sim
  from ptr_jax import selection, train
  bin_sort = envs.suites.get_suite("bin_sort").target_tasks[0]
  config = ptr_sim.get_config("ptr,bin_sort,smoke")
  config.agent = tiny_cql_config()  # what tests/test_train.py compiles: shared in one session
  data = {"prior": episodes(PRIOR_TASKS * 2, 0),
          "target": episodes([TARGET_TASK] * 2, 10, instruction=bin_sort),
          "heldout": episodes([TARGET_TASK] * 2, 20, length=HELDOUT_LENGTH, instruction=bin_sort)}
  for role, role_episodes in data.items():
    path = str(tmp_path / f"{role}.npz")
    envs.save_episodes(path, role_episodes)
    config.data[f"{role}_path"] = path
  config.data.image_size = IMAGE_SIZE
  config.pretrain.update(num_steps=2, log_every=2, checkpoint_every=2, batch_size=BATCH_SIZE)
  config.finetune.update(num_steps=4, log_every=2, checkpoint_every=2, batch_size=BATCH_SIZE)
  workdir = str(tmp_path / "run")
  train.run(config, workdir, "pretrain", progress=False)
  train.run(config, workdir, "finetune", progress=False)
  return workdir, selection.run(config, workdir)


def test_notebook_is_stored_without_outputs():
  cells = read_notebook()
  code = [cell for cell in cells if cell["cell_type"] == "code"]
  assert code and any(cell["cell_type"] == "markdown" for cell in cells)
  assert all(cell["outputs"] == [] and cell["execution_count"] is None for cell in code)
  parameters = [cell for cell in code if "parameters" in cell["metadata"].get("tags", ())]
  assert len(parameters) == 1 and "WORKDIR = " in cell_source(parameters[0])
  # Plain Python only: no IPython magics or shell escapes, so exec() runs what Jupyter runs.
  for cell in code:
    assert not any(line.lstrip().startswith(("%", "!")) for line in cell_source(cell).splitlines())


def test_load_policy_is_exported_lazily():
  import ptr_jax
  from ptr_jax.policy import Policy, load_policy
  assert "load_policy" in ptr_jax.__all__ and "load_policy" in dir(ptr_jax)
  assert ptr_jax.load_policy is load_policy and ptr_jax.Policy is Policy
  with pytest.raises(AttributeError, match="no attribute 'no_such_name'"):
    ptr_jax.no_such_name  # pylint: disable=pointless-statement


def test_notebook_restores_plots_q_and_rolls_out(tmp_path, monkeypatch):
  import envs
  from ptr_jax.policy import Policy
  workdir, record = train_tiny_ptr_run(tmp_path)
  finetune_dir = os.path.join(workdir, "finetune")
  out_dir = str(tmp_path / "notebook")

  matplotlib.use("Agg")  # before the notebook imports pyplot; no display on a test machine
  monkeypatch.chdir(REPO_ROOT)
  monkeypatch.setattr(sys, "path", list(sys.path))  # the notebook may add the repository root
  import matplotlib.pyplot as plt
  try:
    namespace = run_notebook({"WORKDIR": finetune_dir, "NUM_TRAJECTORIES": 2, "NUM_EPISODES": 2,
                              "MAX_STEPS": 3, "OUT_DIR": out_dir})
  finally:
    plt.close("all")

  # 1. The checkpoint that selection.json chose, restored through ptr_jax.load_policy.
  policy = namespace["policy"]
  assert isinstance(policy, Policy)
  assert policy.step == record["selected_step"] and policy.metadata["phase"] == "finetune"
  # 2. Q over the held-out trajectories: finite, one value per step, and the very curves that
  # checkpoint selection scored.
  q_curves = namespace["q_curves"]
  assert [curve.shape for curve in q_curves] == [(HELDOUT_LENGTH,)] * 2
  assert all(np.isfinite(curve).all() for curve in q_curves)
  selected = next(entry for entry in record["checkpoints"] if entry["step"] == policy.step)
  for mine, scored in zip(q_curves, selected["q_curves"]):
    np.testing.assert_allclose(mine, scored, rtol=1e-5, atol=1e-5)
  assert np.mean(namespace["rhos"]) == pytest.approx(selected["score"])
  assert os.path.getsize(namespace["q_plot_path"]) > 0
  # 3. The rollout: as many episodes as asked for, a GIF and a strip of its frames.
  result = namespace["result"]
  assert isinstance(result, envs.EvalResult) and result.num_episodes == 2
  assert result.task == envs.suites.get_suite("bin_sort").target_tasks[0]
  assert 0.0 <= result.success_rate <= 1.0
  assert namespace["video_path"].endswith(".gif") and os.path.dirname(
      namespace["video_path"]) == out_dir
  strip = namespace["frame_strip"]
  assert strip.dtype == np.uint8 and strip.shape[0] == IMAGE_SIZE and strip.shape[2] == 3
