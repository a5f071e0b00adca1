"""Dataset generation: bridge-like episodes, determinism across worker counts, the npz round trip
and its scene version check, kept failures, the TF-free in-memory dataset, the bridge RLDS layout,
and the launcher."""

import json
import os
import pickle
import subprocess
import sys

import numpy as np
import pytest

from envs import demonstrator, generation, scene, suites
from ptr_jax.data import InMemoryDataset, TransitionConfig, metadata
from ptr_jax.data.episode import Episode
from ptr_jax.types import ActionBounds

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _jobs():
  spec = suites.get_suite("bin_sort").prior
  return [generation.EpisodeJob(spec.name, i, setup, suites.horizon(setup.task))
          for i, (setup, _) in enumerate(spec.sized_setups("smoke")[:3])]


@pytest.fixture(scope="module")
def episodes():
  generated, stats = generation.generate(_jobs(), seed=5, image_size=32, workers=1,
                                         progress=False)
  assert stats.episodes == 3 and stats.episodes_per_second_per_core > 0
  assert stats.failures == 0 and all(outcome.success for outcome in stats.outcomes)
  return generated


def test_episodes_look_like_bridge(episodes):
  bounds = ActionBounds()
  for i, episode in enumerate(episodes):
    frames = episode.images["image_0"]
    assert frames.dtype == np.uint8 and frames.shape == (len(episode), 32, 32, 3)
    assert episode.states.dtype == np.float32 and episode.states.shape == (len(episode), 7)
    assert episode.actions.dtype == np.float32 and episode.actions.shape == (len(episode), 7)
    assert np.all(episode.actions >= np.array(bounds.low) - 1e-6)
    assert np.all(episode.actions <= np.array(bounds.high) + 1e-6)
    assert 20 <= len(episode) <= suites.PICK_PLACE_MAX_STEPS
    assert episode.episode_id == i
    source = metadata.parse_file_path(episode.file_path)
    assert source.scene_folder.startswith("simkitchen") and source.split == "train"
    assert source.collection == f"ptr_sim_v{scene.SCENE_VERSION}"
    assert generation.scene_version_of(episode.file_path) == scene.SCENE_VERSION
    assert episode.language_instruction.startswith("put the ")
    # The state's xyz follows the actions (a_t ~ s_t+1 - s_t) as in teleoperated bridge data.
    moved = np.diff(episode.states[:, :3], axis=0)
    assert np.corrcoef(moved.ravel(), episode.actions[:-1, :3].ravel())[0, 1] > 0.9


def test_generation_is_deterministic_across_worker_counts(episodes):
  parallel, _ = generation.generate(_jobs(), seed=5, image_size=32, workers=2, progress=False)
  for a, b in zip(episodes, parallel):
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.images["image_0"], b.images["image_0"])
    assert a.file_path == b.file_path
  other_seed, _ = generation.generate(_jobs()[:1], seed=6, image_size=32, progress=False)
  assert not np.array_equal(other_seed[0].states[:5], episodes[0].states[:5])


def test_recording_without_rendering_gives_the_same_demos_and_their_object_poses(episodes):
  (job, (recording,), _), = generation.record_jobs(_jobs()[:1], seed=5, image_size=None,
                                                   progress=False)
  assert recording.images is None and recording.success
  np.testing.assert_array_equal(recording.states, episodes[0].states)
  np.testing.assert_array_equal(recording.actions, episodes[0].actions)
  num_objects = len(job.setup.task.objects) + len(job.setup.distractors)
  assert recording.object_poses.shape == (len(episodes[0]), num_objects, 7)
  # The task's object (pose 0) is carried: lifted above where it rested and moved across.
  path = recording.object_poses[:, 0, :3]
  assert path[:, 2].max() > path[0, 2] + 0.03
  assert np.linalg.norm(path[-1, :2] - path[0, :2]) > 0.05
  # The demonstrator's noise is the caller's: without it the same job moves otherwise.
  (_, (steady,), _), = generation.record_jobs(
      _jobs()[:1], seed=5, image_size=None, progress=False,
      demo_config=demonstrator.DemoConfig(noise=0.0))
  assert not np.array_equal(steady.actions[:5], recording.actions[:5])


def test_npz_round_trip_and_in_memory_dataset(episodes, tmp_path):
  path = str(tmp_path / "smoke.npz")
  generation.save_episodes(path, episodes)
  loaded = generation.load_episodes(path)
  assert [e.file_path for e in loaded] == [e.file_path for e in episodes]
  for a, b in zip(episodes, loaded):
    np.testing.assert_array_equal(a.images["image_0"], b.images["image_0"])
    np.testing.assert_array_equal(a.actions, b.actions)
  side = loaded[0].images["image_0"].shape[1]
  dataset = InMemoryDataset.from_episodes(loaded, config=TransitionConfig(image_size=side))
  assert dataset.images.shape[:2] == (sum(len(e) for e in episodes), side)
  assert all(e.language_instruction in dataset.vocab for e in episodes)


def test_datasets_of_another_scene_version_are_refused(episodes, tmp_path):
  # A file of the first scene (collection "ptr_sim", no version stored) ...
  old = [Episode(images=e.images, states=e.states, actions=e.actions,
                 language_instruction=e.language_instruction,
                 file_path=e.file_path.replace(generation.COLLECTION, "ptr_sim"),
                 episode_id=e.episode_id) for e in episodes]
  with pytest.raises(ValueError, match="scene version"):
    generation.save_episodes(str(tmp_path / "old.npz"), old)
  path = str(tmp_path / "old.npz")
  np.savez(path, meta=np.frombuffer(pickle.dumps(
      [(["image_0"], e.language_instruction, e.file_path, e.episode_id) for e in old]), np.uint8))
  with pytest.raises(ValueError, match=rf"no scene version .* this simulator is scene version "
                                       rf"{scene.SCENE_VERSION}"):
    generation.load_episodes(path)
  # ... and a mix of versions in one dataset: both refused, naming the versions found.
  mixed = [episodes[0], old[1]]
  assert [generation.scene_version_of(e.file_path) for e in mixed] == [scene.SCENE_VERSION, 1]
  with pytest.raises(ValueError, match=rf"scene version\(s\) 1, {scene.SCENE_VERSION}; this "
                                       r"simulator is scene"):
    generation.check_scene_versions([e.file_path for e in mixed])
  generation.check_scene_versions([e.file_path for e in episodes])   # this version passes


def test_failed_attempts_are_kept_when_asked_and_labelled(tmp_path):
  # Six steps never reach the bin: every attempt fails until the attempts run out ...
  spec = suites.get_suite("bin_sort").prior
  job = generation.EpisodeJob(spec.name, 0, spec.setups[0], 6)   # too short to succeed
  with pytest.raises(RuntimeError, match="no successful demonstration"):
    generation.record_jobs([job], seed=0, image_size=None, progress=False)
  # ... so keep one that can succeed, with its failed attempts before it.
  jobs = [generation.EpisodeJob(spec.name, i, spec.setups[0], 26) for i in range(3)]
  kept, stats = generation.generate(jobs, seed=1, image_size=16, progress=False,
                                    keep_failures=True)
  assert stats.failures >= 1 and stats.episodes == 3 + stats.failures
  path = str(tmp_path / "with_failures.npz")
  generation.save_episodes(path, kept, stats.outcomes)
  outcomes = generation.load_outcomes(path)
  assert [o.success for o in outcomes] == [o.success for o in stats.outcomes]
  for outcome, recorded, episode in zip(outcomes, stats.outcomes, kept):
    np.testing.assert_array_equal(outcome.rewards, recorded.rewards)
    assert outcome.rewards.shape == (len(episode),)
    if outcome.success:      # a demonstration ends solved; a failure was cut off unfinished
      assert outcome.rewards[-1] == 1.0
  assert any(not o.success and not o.rewards.any() for o in outcomes)
  assert len(generation.load_episodes(path)) == 3     # the successes only, by default
  assert len(generation.load_episodes(path, include_failures=True)) == len(kept)


def test_rlds_dataset_matches_the_bridge_layout(episodes, tmp_path):
  pytest.importorskip("tensorflow_datasets")
  from ptr_jax.data import index as index_lib
  from ptr_jax.data import write_rlds_dataset

  write_rlds_dataset(episodes, str(tmp_path), "ptr_sim_test")
  index = index_lib.load_index(str(tmp_path), "ptr_sim_test", require_valid=False)
  assert index.report.ok, index.report.format_problems()
  assert index.report.episodes == len(episodes)
  assert set(index.report.scenes) == {metadata.parse_file_path(e.file_path).scene_folder
                                      for e in episodes}


def test_rlds_datasets_of_another_scene_version_are_refused(episodes, tmp_path):
  pytest.importorskip("tensorflow_datasets")
  from experiments.configs import ptr_sim
  from ptr_jax import training_data
  from ptr_jax.data import write_rlds_dataset
  old = [Episode(images=e.images, states=e.states, actions=e.actions,
                 language_instruction=e.language_instruction,
                 file_path=e.file_path.replace(generation.COLLECTION, "ptr_sim_v3"),
                 episode_id=e.episode_id) for e in episodes]
  write_rlds_dataset(episodes, str(tmp_path), "ptr_sim_now", image_size=32)
  write_rlds_dataset(old, str(tmp_path), "ptr_sim_old", image_size=32)
  assert metadata.is_simulated(episodes[0].file_path)
  assert not metadata.is_simulated(
      "/x/numpy_256/bridge_data_v2/datacol2_toykitchen7/drawer_pnp/01/train/out.npy")
  assert not metadata.is_simulated("/somewhere/else/out.npy")   # no known layout
  data = ptr_sim.get_config("bc_target_only,smoke").data
  data.update(format="rlds", prior_path="", target_path=str(tmp_path / "ptr_sim_now"),
              heldout_path="", heldout_fraction=0.0, image_size=32, stored_image_size=32)
  _, target, _ = training_data.load_datasets(data, include_prior=False)
  assert target.num_episodes == len(episodes)
  data.target_path = str(tmp_path / "ptr_sim_old")
  refused = (rf"ptr_sim_old: simulated episodes of scene version\(s\) 3; this simulator is "
             rf"scene version {scene.SCENE_VERSION}")
  with pytest.raises(ValueError, match=refused):
    training_data.load_datasets(data, include_prior=False)
  # The streamed prior (tf.data) checks its selected episodes too.
  config = ptr_sim.get_config("bc_finetune,smoke")
  config.data.update(data.to_dict())
  config.data.update(prior_path=str(tmp_path / "ptr_sim_old"),
                     target_path=str(tmp_path / "ptr_sim_now"), stream_prior=True,
                     num_threads=1, shuffle_buffer=8)
  with pytest.raises(ValueError, match=refused):
    training_data.experiment_data(config, "pretrain")


def test_launcher_writes_a_smoke_suite(tmp_path):
  command = [sys.executable, "-m", "launch.generate_data", "--suite=pick_place",
             "--size=smoke", f"--out_dir={tmp_path}", "--format=npz", "--datasets=target",
             "--image_size=16"]
  output = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=120,
                          env={**os.environ, "JAX_PLATFORMS": "cpu"})
  assert output.returncode == 0, output.stderr[-2000:]
  line = json.loads([l for l in output.stdout.splitlines() if l.startswith("{")][-1])
  assert line["episodes"] == 1 and line["episodes_per_second_per_core"] > 0
  assert line["scene_version"] == scene.SCENE_VERSION and line["noise"] == 0.1
  episodes = generation.load_episodes(line["path"])
  assert {e.language_instruction for e in episodes} == set(
      suites.get_suite("pick_place").target_tasks)
  bad = subprocess.run(command[:-1] + ["--image_size=100"], cwd=ROOT, capture_output=True,
                       text=True, timeout=120, env={**os.environ, "JAX_PLATFORMS": "cpu"})
  assert bad.returncode != 0 and "image size 100 is not served" in bad.stderr
