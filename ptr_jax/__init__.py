"""ptr-jax: PTR (multi-task CQL pre-training + offline fine-tuning) in JAX/Flax.

    import ptr_jax
    policy = ptr_jax.load_policy("runs/quickstart/ptr/seed_0/finetune")  # latest checkpoint
    actions = policy(images, states, "put the spoon in the pot")           # raw robot actions

`load_policy` and `Policy` are `ptr_jax.policy.load_policy` / `.Policy`, imported on first
use (PEP 562): `import ptr_jax.data` must stay free of JAX, and every submodule import runs this
file first, so nothing heavy may be imported here eagerly. Nothing here imports TensorFlow.
"""

import importlib

# public name -> the module that defines it
_LAZY_EXPORTS = {"load_policy": "ptr_jax.policy", "Policy": "ptr_jax.policy"}

__all__ = sorted(_LAZY_EXPORTS)


def __getattr__(name: str):
  if name in _LAZY_EXPORTS:
    value = getattr(importlib.import_module(_LAZY_EXPORTS[name]), name)
    globals()[name] = value  # later look-ups bypass this hook
    return value
  raise AttributeError(f"module 'ptr_jax' has no attribute {name!r}")


def __dir__():
  return sorted(set(globals()) | set(_LAZY_EXPORTS))
