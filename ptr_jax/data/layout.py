"""The bridge_dataset 1.0.0 RLDS layout, described without TensorFlow.

A layout is a flat mapping from feature path ("steps/observation/image_0") to a `FeatureSpec`.
`expected_layout` gives the published layout (image size configurable: simulated datasets are
written at 256x256 like bridge by default, or smaller with `generate_data --stored_image_size`);
`rlds_io.features_layout` flattens what a TFDS builder actually stores into the same form, and
`compare_layouts` lists the differences as readable problems. The writer builds its TFDS features
from this description, so the reader, the writer and the validator cannot disagree about the layout.
"""

from __future__ import annotations

import dataclasses

from ptr_jax.data.episode import ACTION_DIMS, CAMERA_KEYS, STATE_DIMS

LANGUAGE_EMBEDDING_DIMS = 512
BRIDGE_IMAGE_SIZE = 256


@dataclasses.dataclass(frozen=True)
class FeatureSpec:
  """One leaf feature of an RLDS dataset.

  kind: "image" (JPEG-encoded uint8 frame), "tensor" (fixed-shape numeric array, including
    scalars) or "text" (a string).
  shape: per-step (under "steps/") or per-episode shape.
  dtype: numpy dtype name ("uint8", "float32", "bool", "int32", "string").
  encoding: image encoding ("jpeg"), "" for other kinds.
  """

  kind: str
  shape: tuple[int, ...]
  dtype: str
  encoding: str = ""

  def describe(self) -> str:
    encoding = f", {self.encoding}" if self.encoding else ""
    return f"{self.kind}{list(self.shape)} {self.dtype}{encoding}"


def expected_layout(image_size: int = BRIDGE_IMAGE_SIZE) -> dict[str, FeatureSpec]:
  """The bridge_dataset 1.0.0 features, with image_0..3 of shape (image_size, image_size, 3)."""
  if image_size <= 0:
    raise ValueError(f"expected_layout: image_size must be positive, got {image_size}")
  scalar_float = FeatureSpec("tensor", (), "float32")
  scalar_bool = FeatureSpec("tensor", (), "bool")
  layout = {
      "episode_metadata/episode_id": FeatureSpec("tensor", (), "int32"),
      "episode_metadata/file_path": FeatureSpec("text", (), "string"),
      "episode_metadata/has_language": scalar_bool,
      "steps/action": FeatureSpec("tensor", (ACTION_DIMS,), "float32"),
      "steps/discount": scalar_float,
      "steps/is_first": scalar_bool,
      "steps/is_last": scalar_bool,
      "steps/is_terminal": scalar_bool,
      "steps/language_embedding": FeatureSpec("tensor", (LANGUAGE_EMBEDDING_DIMS,), "float32"),
      "steps/language_instruction": FeatureSpec("text", (), "string"),
      "steps/observation/state": FeatureSpec("tensor", (STATE_DIMS,), "float32"),
      "steps/reward": scalar_float,
  }
  for camera in CAMERA_KEYS:
    layout[f"episode_metadata/has_{camera}"] = scalar_bool
    layout[f"steps/observation/{camera}"] = FeatureSpec(
        "image", (image_size, image_size, 3), "uint8", "jpeg")
  return dict(sorted(layout.items()))


def compare_layouts(actual: dict[str, FeatureSpec],
                    expected: dict[str, FeatureSpec]) -> list[str]:
  """Human-readable differences between a stored layout and the expected one (empty if equal)."""
  problems = []
  for path in sorted(set(expected) - set(actual)):
    problems.append(f"layout: missing feature {path} (expected {expected[path].describe()})")
  for path in sorted(set(actual) - set(expected)):
    problems.append(f"layout: unexpected feature {path} ({actual[path].describe()})")
  for path in sorted(set(actual) & set(expected)):
    if actual[path] != expected[path]:
      problems.append(f"layout: feature {path} is {actual[path].describe()}, "
                      f"expected {expected[path].describe()}")
  images = [path for path in actual
            if path.startswith("steps/observation/image_") and path in expected]
  stored_sizes = {actual[path].shape for path in images}
  resized = any(actual[path].shape != expected[path].shape for path in images)
  if resized and len(stored_sizes) == 1 and all("steps/observation/image_" in problem
                                                for problem in problems):
    height, width, _ = stored_sizes.pop()
    problems.append(f"layout: the stored frames are {height}x{width}; if that is intended (e.g. "
                    f"a simulated dataset), validate with image_size={height} "
                    f"(--image_size={height})")
  if problems and _looks_like_oxe_bridge(actual):
    problems.insert(0, "layout: this looks like the Open X-Embodiment 'bridge' 0.1.0 layout "
                       "(observation/image 480x640, dict action); use bridge_dataset 1.0.0 "
                       "(BridgeData V2) or a dataset written by ptr_jax.data.write_rlds_dataset")
  return problems


def _looks_like_oxe_bridge(actual: dict[str, FeatureSpec]) -> bool:
  return "steps/observation/image" in actual or any(
      path.startswith("steps/action/") for path in actual)
