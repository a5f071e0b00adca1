"""What a checkpoint's metadata says about the run that wrote it, and whether this run fits it:
configs as JSON and back, a stored agent config with the fields added since at their defaults,
and the compatibility check that resuming, fine-tuning and AW-BC run before any array is read.
"""

from __future__ import annotations

import json
from typing import Any, Iterable, Mapping

import ml_collections

from ptr_jax.agents import configs
from ptr_jax.data.vocab import TaskVocabulary
from ptr_jax.types import ActionBounds


def config_to_json(config: ml_collections.ConfigDict) -> dict:
  """A ConfigDict as a plain JSON-ready dict (tuples become lists)."""
  return json.loads(config.to_json_best_effort(sort_keys=True))


def config_from_json(data: Mapping) -> ml_collections.ConfigDict:
  """The inverse of `config_to_json`; lists become tuples again (networks hash their fields)."""
  def to_tuples(value):
    if isinstance(value, Mapping):
      return {key: to_tuples(item) for key, item in value.items()}
    if isinstance(value, list):
      return tuple(to_tuples(item) for item in value)
    return value
  return ml_collections.ConfigDict(to_tuples(dict(data)))


def _with_defaults(stored: Mapping, defaults: Mapping) -> dict:
  merged = dict(defaults)
  for key, value in stored.items():
    default = defaults.get(key)
    merged[key] = (_with_defaults(value, default) if isinstance(value, Mapping)
                   and isinstance(default, Mapping) else value)
  return merged


def stored_agent_json(metadata: Mapping) -> dict:
  """A checkpoint's agent config (JSON) with every field that the library added after it was
  written at its default, which is how that older code behaved; stored fields win."""
  stored = metadata["agent_config"]
  defaults = configs.get_config(stored["kind"], stored["encoder"]["architecture"])
  return _with_defaults(stored, config_to_json(defaults))


def stored_agent_config(metadata: Mapping) -> ml_collections.ConfigDict:
  """`stored_agent_json` as a ConfigDict: the config to rebuild a checkpoint's agent with."""
  return config_from_json(stored_agent_json(metadata))


def action_bounds_to_json(bounds: ActionBounds) -> dict:
  return {"low": [float(value) for value in bounds.low],
          "high": [float(value) for value in bounds.high]}


def _flatten(tree: Any, prefix: str = "") -> dict[str, Any]:
  if isinstance(tree, Mapping):
    flat = {}
    for key, value in tree.items():
      flat.update(_flatten(value, f"{prefix}{key}."))
    return flat or {prefix.rstrip("."): {}}
  return {prefix.rstrip("."): tree}


def config_differences(here: Mapping, stored: Mapping, ignore: Iterable[str] = ()) -> list[str]:
  """Dotted keys whose values differ between two JSON config dicts, formatted for a message.

  ignore: dotted keys (or prefixes ending in ".") that may differ.
  A key that only `here` has, set to None, matches: an optional field (a placeholder) added to
  the configs after the checkpoint was written is unset there, as the older code behaved.
  """
  ignore = tuple(ignore)
  flat_here, flat_stored = _flatten(here), _flatten(stored)
  differences = []
  for key in sorted(set(flat_here) | set(flat_stored)):
    if any(key == skip or (skip.endswith(".") and key.startswith(skip)) for skip in ignore):
      continue
    missing = "<absent>"
    mine, theirs = flat_here.get(key, missing), flat_stored.get(key, missing)
    if mine != theirs and not (mine is None and theirs is missing):
      differences.append(f"{key}: {mine!r} here, {theirs!r} in the checkpoint")
  return differences


def check_compatible(metadata: Mapping, config, vocab: TaskVocabulary, *,
                     action_bounds: ActionBounds | None = None, image_size: int | None = None,
                     dataset_fingerprint: Mapping[str, str] | None = None,
                     exact_vocab: bool = False, experiment_config=None,
                     experiment_ignore: Iterable[str] = ()) -> None:
  """Raises ValueError naming the first mismatched field unless the checkpoint fits this run.

  config: the agent config; it must equal the checkpoint's exactly (networks, losses and
    optimisers all shape the saved state), a field added to the library since then counting as
    its default (`stored_agent_json`).
  vocab: must extend the checkpoint's vocabulary (same slots; only reserved placeholders may be
    bound); with exact_vocab (resuming), it must be the same vocabulary, aliases included.
  action_bounds, image_size: compared when given.
  dataset_fingerprint: {"prior": ..., "target": ...}; each given entry must match (resuming).
  experiment_config: the whole experiment config, compared except `experiment_ignore` keys.
  """
  where = f"checkpoint step {metadata.get('step', '?')}"
  differences = config_differences(config_to_json(config), stored_agent_json(metadata))
  if differences:
    raise ValueError(f"agent config mismatch with {where} ({len(differences)} field(s)): "
                     + "; ".join(f"agent.{difference}" for difference in differences))
  stored_vocab = TaskVocabulary.from_dict(metadata["vocab"])
  vocab.check_compatible(stored_vocab)
  if exact_vocab and vocab != stored_vocab:
    raise ValueError(f"task vocabulary mismatch with {where}: {vocab.to_dict()} here, "
                     f"{stored_vocab.to_dict()} in the checkpoint")
  bounds = None if action_bounds is None else action_bounds_to_json(action_bounds)
  if bounds is not None and bounds != metadata["action_bounds"]:
    raise ValueError(f"action_bounds mismatch with {where}: {bounds} here, "
                     f"{metadata['action_bounds']} in the checkpoint")
  if image_size is not None and int(image_size) != int(metadata["image_size"]):
    raise ValueError(f"image_size mismatch with {where}: {image_size} here, "
                     f"{metadata['image_size']} in the checkpoint")
  stored_fingerprints = metadata.get("dataset_fingerprint") or {}
  for role, fingerprint in (dataset_fingerprint or {}).items():
    if fingerprint != stored_fingerprints.get(role):
      raise ValueError(f"dataset_fingerprint mismatch with {where}: the {role} data is "
                       f"{fingerprint} here, {stored_fingerprints.get(role)} in the checkpoint "
                       "(a resumed run must read the same data)")
  if experiment_config is not None:
    differences = config_differences(config_to_json(experiment_config),
                                     metadata.get("config", {}), experiment_ignore)
    if differences:
      raise ValueError(f"config mismatch with {where} ({len(differences)} field(s)): "
                       + "; ".join(differences))
