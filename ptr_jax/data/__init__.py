"""The data side of PTR: bridge-layout RLDS datasets, labelling, mixing and validation.

Importing this package imports neither jax nor tensorflow: the RLDS functions import TensorFlow
lazily when called, and the in-memory path needs only numpy and PIL (the GPU machines have no
TensorFlow). The device-resident variant lives in `ptr_jax.device_data`, outside this package,
because it needs jax.
"""

from ptr_jax.data.episode import CAMERA_KEYS, Episode, make_file_path
from ptr_jax.data.filters import EpisodeFilter, select_episodes, split_by_episode
from ptr_jax.data.index import DatasetIndex, EpisodeRecord, build_index, load_index
from ptr_jax.data.labels import EpisodeLabels, TransitionConfig, label_episode, resize_frames
from ptr_jax.data.layout import compare_layouts, expected_layout
from ptr_jax.data.memory import InMemoryDataset, InMemorySampler, episode_task
from ptr_jax.data.metadata import normalize_scene, normalize_task, parse_file_path
from ptr_jax.data.mixing import BatchMixer, MixingSchedule
from ptr_jax.data.plan import DataPlan, DataPlanError, make_plan
from ptr_jax.data.pipeline import (PipelineConfig, RldsTransitionSource, read_episodes,
                                   transition_dataset)
from ptr_jax.data.statistics import ActionStatistics
from ptr_jax.data.validate import (DataValidationError, ValidationReport, check_episode,
                                   require_valid)
from ptr_jax.data.vocab import TaskVocabulary
from ptr_jax.data.writer import write_examples, write_rlds_dataset

__all__ = [
    "ActionStatistics", "BatchMixer", "CAMERA_KEYS", "DataPlan", "DataPlanError",
    "DataValidationError", "DatasetIndex", "Episode", "EpisodeFilter", "EpisodeLabels",
    "EpisodeRecord", "InMemoryDataset", "InMemorySampler", "MixingSchedule", "PipelineConfig",
    "RldsTransitionSource", "TaskVocabulary", "TransitionConfig", "ValidationReport",
    "build_index", "check_episode", "compare_layouts", "episode_task", "expected_layout",
    "label_episode", "load_index", "make_file_path", "make_plan", "normalize_scene",
    "normalize_task", "parse_file_path", "read_episodes", "require_valid", "resize_frames",
    "select_episodes", "split_by_episode", "transition_dataset", "write_examples",
    "write_rlds_dataset",
]
