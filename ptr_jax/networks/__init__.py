"""PTR networks: image encoders, the critic ensemble and the policies."""

from ptr_jax.networks.critic import Critic, CriticEnsemble, CriticHead
from ptr_jax.networks.encoders import ImageEncoder, encoder_kwargs
from ptr_jax.networks.policies import (AutoregressivePolicy, DeterministicPolicy, GaussianPolicy,
                                       TanhGaussian)
