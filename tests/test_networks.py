"""Encoders, poolings, the critic ensemble and the policies."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ptr_jax import networks
from ptr_jax.agents import common, configs
from ptr_jax.networks.policies import action_bins, discretize
from tests.conftest import tiny_cql_config

ENCODER = dict(architecture="small_conv", norm="group", num_groups=4, num_filters=4,
               stage_strides=(2, 1, 1, 1), pooling="spatial_learned", num_spatial_features=0,
               embed_dim=16)
HEAD = dict(hidden_dims=(32, 32))


def _shapes_of(module, *args):
  variables = jax.eval_shape(module.init, jax.random.key(0), *args)
  out = jax.eval_shape(module.apply, variables, *args)
  return variables, out


@pytest.mark.parametrize("architecture,channels", [("resnet18", 512), ("resnet34", 512),
                                                   ("resnet50", 2048)])
def test_resnet_feature_map_is_16x16_at_128(architecture, channels):
  stage_sizes, block = networks.encoders.RESNET_LAYOUTS[architecture]
  backbone = networks.encoders.ResNetBackbone(stage_sizes=stage_sizes, block=block)
  _, out = _shapes_of(backbone, jnp.zeros((1, 128, 128, 3)))
  assert out.shape == (1, 16, 16, channels)


def test_spatial_embedding_k_defaults_follow_the_authors():
  for architecture, k, channels in [("resnet34", 8, 512), ("resnet50", 4, 2048)]:
    encoder = networks.ImageEncoder(architecture=architecture, embed_dim=256)
    variables, out = _shapes_of(encoder, jnp.zeros((2, 128, 128, 3)))
    kernel = variables["params"]["spatial_embedding"]["kernel"]
    assert kernel.shape == (16, 16, channels, k)
    assert variables["params"]["bottleneck"]["kernel"].shape == (channels * k, 256)
    assert out.shape == (2, 256)


@pytest.mark.parametrize("norm", ["group", "batch", "layer", "none"])
@pytest.mark.parametrize("pooling", ["spatial_learned", "spatial_softmax", "avg"])
def test_every_norm_and_pooling_builds(norm, pooling):
  encoder = networks.ImageEncoder(architecture="resnet18", norm=norm, pooling=pooling,
                                  num_filters=8, embed_dim=16)
  variables, out = _shapes_of(encoder, jnp.zeros((2, 32, 32, 3)))
  assert out.shape == (2, 16)
  assert ("batch_stats" in variables) == (norm == "batch")


@pytest.mark.parametrize("architecture", ["small_conv", "impala"])
def test_small_encoders_embed(architecture):
  encoder = networks.ImageEncoder(architecture=architecture, embed_dim=16)
  variables = jax.jit(encoder.init)(jax.random.key(0), jnp.zeros((2, 32, 32, 3)))
  out = jax.jit(encoder.apply)(variables, jax.random.uniform(jax.random.key(1), (2, 32, 32, 3)))
  assert out.shape == (2, 16) and np.all(np.abs(np.asarray(out)) <= 1.0)


def test_batchnorm_statistics_move_in_training_only():
  encoder = networks.ImageEncoder(architecture="small_conv", norm="batch", embed_dim=8,
                                  train=True)
  images = jax.random.uniform(jax.random.key(1), (4, 32, 32, 3))
  variables = jax.jit(encoder.init)(jax.random.key(0), images)
  params, stats = common.split_variables(variables)
  _, new_stats = jax.jit(lambda p, s: common.apply(encoder, p, s, images, update_stats=True))(
      params, stats)
  moved = jax.tree.leaves(jax.tree.map(lambda a, b: float(jnp.abs(a - b).max()), stats, new_stats))
  assert max(moved) > 0
  _, same = jax.jit(lambda p, s: common.apply(encoder, p, s, images))(params, stats)
  jax.tree.map(np.testing.assert_array_equal, same, stats)


def _ensemble_inputs(batch=5):
  key = jax.random.key(3)
  images = jax.random.uniform(key, (batch, 16, 16, 3))
  tasks = jax.nn.one_hot(jnp.arange(batch) % 3, 3)
  actions = jax.random.uniform(jax.random.key(4), (batch, 7), minval=-1, maxval=1)
  return images, tasks, actions


def test_ensemble_members_differ_and_equal_separately_built_critics():
  images, tasks, actions = _ensemble_inputs()
  ensemble = networks.CriticEnsemble(encoder=ENCODER, head=HEAD, num_qs=2)
  params = jax.jit(ensemble.init)(jax.random.key(0), images, tasks, actions)["params"]
  q = jax.jit(ensemble.apply)({"params": params}, images, tasks, actions)
  assert q.shape == (2, 5)
  assert not np.allclose(q[0], q[1])  # split param rngs: members start different
  for leaf in jax.tree.leaves(params):  # the encoder is inside the vmap: every leaf is stacked
    assert leaf.shape[0] == 2
  single = networks.Critic(encoder=ENCODER, head=HEAD)
  for member in range(2):
    member_params = jax.tree.map(lambda x: x[member], params)
    q_single = jax.jit(single.apply)({"params": member_params}, images, tasks, actions)
    np.testing.assert_allclose(np.asarray(q_single), np.asarray(q[member]), rtol=1e-5, atol=1e-6)


def test_shared_encoder_has_one_encoder_and_two_heads():
  images, tasks, actions = _ensemble_inputs()
  ensemble = networks.CriticEnsemble(encoder=ENCODER, head=HEAD, num_qs=2, share_encoder=True)
  params = ensemble.init(jax.random.key(0), images, tasks, actions)["params"]
  encoder_kernel = params["image_encoder"]["backbone"]["conv0"]["kernel"]
  assert encoder_kernel.shape == (3, 3, 3, 32)
  assert params["critic_head"]["q"]["kernel"].shape[0] == 2
  embeddings = ensemble.apply({"params": params}, images, method=ensemble.encode)
  assert embeddings.shape == (5, 16)
  q = ensemble.apply({"params": params}, images, tasks, actions)
  assert q.shape == (2, 5) and not np.allclose(q[0], q[1])


def test_decoding_tiled_embeddings_equals_full_forward():
  images, tasks, actions = _ensemble_inputs()
  ensemble = networks.CriticEnsemble(encoder=ENCODER, head=HEAD, num_qs=2)
  variables = ensemble.init(jax.random.key(0), images, tasks, actions)
  embeddings = ensemble.apply(variables, images, method=ensemble.encode)
  other = -actions
  tiled = common.tile_rows(embeddings, 2, ensemble_axis=True)
  q = ensemble.apply(variables, tiled, common.tile_rows(tasks, 2),
                     jnp.concatenate([actions, other]), method=ensemble.decode)
  np.testing.assert_allclose(q[:, :5], ensemble.apply(variables, images, tasks, actions), atol=1e-5)
  np.testing.assert_allclose(q[:, 5:], ensemble.apply(variables, images, tasks, other), atol=1e-5)


def test_task_id_changes_the_critic_output():
  images, tasks, actions = _ensemble_inputs()
  ensemble = networks.CriticEnsemble(encoder=ENCODER, head=HEAD, num_qs=2)
  variables = ensemble.init(jax.random.key(0), images, tasks, actions)
  q = ensemble.apply(variables, images, tasks, actions)
  q_other_task = ensemble.apply(variables, images, jnp.roll(tasks, 1, axis=-1), actions)
  assert np.abs(np.asarray(q - q_other_task)).min() > 1e-6


@pytest.mark.parametrize("every_layer", [True, False])
def test_action_reaches_later_layers_only_when_fed_every_layer(every_layer):
  """Zero the action's weights in the first layer: Q must still depend on the action exactly when
  the action is concatenated to the later layers too."""
  images, tasks, actions = _ensemble_inputs()
  head = dict(hidden_dims=(32, 32), action_every_layer=every_layer)
  ensemble = networks.CriticEnsemble(encoder=ENCODER, head=head, num_qs=2)
  params = ensemble.init(jax.random.key(0), images, tasks, actions)["params"]
  first = params["critic_head"]["dense0"]["kernel"]  # (num_qs, D + N + A, 32); action rows last
  params["critic_head"]["dense0"]["kernel"] = first.at[:, -7:].set(0.0)
  second_in = params["critic_head"]["dense1"]["kernel"].shape[1]
  assert second_in == 32 + (7 if every_layer else 0)
  q = ensemble.apply({"params": params}, images, tasks, actions)
  q_other = ensemble.apply({"params": params}, images, tasks, -actions)
  changed = np.abs(np.asarray(q - q_other)).max()
  assert (changed > 1e-6) == every_layer


def test_tanh_gaussian_log_prob_matches_its_samples():
  mean = jnp.array([[0.3, -0.2]])
  log_std = jnp.array([[-0.5, 0.1]])
  actions, log_probs = networks.TanhGaussian.sample(mean, log_std, jax.random.key(0), 64)
  assert actions.shape == (64, 1, 2) and log_probs.shape == (64, 1)
  recomputed = networks.TanhGaussian.log_prob(mean, log_std, actions)
  np.testing.assert_allclose(np.asarray(recomputed), np.asarray(log_probs), rtol=1e-3, atol=1e-3)
  # Density integrates to ~1 over (-1, 1) for a 1-D slice (numerical check of the Jacobian).
  grid = jnp.linspace(-0.999, 0.999, 4001)[:, None, None]
  density = jnp.exp(networks.TanhGaussian.log_prob(mean[:, :1], log_std[:, :1], grid))
  assert abs(float(jnp.trapezoid(density[:, 0], grid[:, 0, 0])) - 1.0) < 1e-2


def test_gaussian_policy_clips_log_std():
  config = tiny_cql_config()
  policy = common.make_policy(config, 7, train=False)
  images, tasks, _ = _ensemble_inputs()
  states = jnp.zeros((5, 7))
  variables = policy.init(jax.random.key(0), images, states, tasks)
  variables = jax.tree.map(lambda x: x * 1e3, variables)  # blow the head up
  _, log_std = policy.apply(variables, images, states, tasks)
  assert float(log_std.min()) >= -5.0 and float(log_std.max()) <= 2.0


def test_discretisation_round_trips_bin_centres():
  centres = action_bins(100)
  assert centres.shape == (100,) and float(centres[0]) > -1 and float(centres[-1]) < 1
  np.testing.assert_array_equal(np.asarray(discretize(centres, 100)), np.arange(100))
  assert int(discretize(jnp.array(1.0), 100)) == 99 and int(discretize(jnp.array(-1.0), 100)) == 0


def test_autoregressive_policy_conditions_on_earlier_dimensions_only():
  policy = networks.AutoregressivePolicy(encoder=ENCODER, action_dim=3, hidden_dims=(16, 16),
                                         num_bins=5)
  images, tasks, _ = _ensemble_inputs()
  states = jnp.zeros((5, 7))
  actions = jax.random.uniform(jax.random.key(1), (5, 3), minval=-1, maxval=1)
  variables = policy.init(jax.random.key(0), images, states, tasks, actions)
  logits = policy.apply(variables, images, states, tasks, actions)
  assert logits.shape == (5, 3, 5)
  changed_last = actions.at[:, 2].set(-actions[:, 2])
  np.testing.assert_allclose(policy.apply(variables, images, states, tasks, changed_last), logits,
                             atol=1e-6)  # a_2 influences no dimension's logits
  changed_first = actions.at[:, 0].set(0.95)
  other = policy.apply(variables, images, states, tasks, changed_first)
  np.testing.assert_allclose(other[:, 0], logits[:, 0], atol=1e-6)
  assert np.abs(np.asarray(other[:, 1:] - logits[:, 1:])).max() > 1e-6


def test_agent_configs_build_every_policy_kind():
  for kind in ("gaussian", "deterministic", "autoregressive"):
    config = tiny_cql_config()
    config.policy.kind = kind
    assert common.make_policy(config, 7, train=True) is not None
  with pytest.raises(ValueError, match="unknown policy kind"):
    config.policy.kind = "diffusion"
    common.make_policy(config, 7, train=True)
  with pytest.raises(ValueError, match="unknown agent kind"):
    configs.get_config("iql")
