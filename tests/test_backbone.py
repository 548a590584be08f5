"""The frozen backbone reproduces the SB3 policy's deterministic action, split at the latent."""

import gymnasium
import numpy as np
import pytest
import torch.nn as nn
from stable_baselines3 import PPO

from pipeline.backbone import Backbone


def _model(activation=nn.Tanh, seed=3):
    env = gymnasium.make("Pendulum-v1")  # action bounds +-2: the clipping is not the unit box
    kwargs = {"net_arch": {"pi": [16, 8], "vf": [8]}, "activation_fn": activation}
    return PPO("MlpPolicy", env, policy_kwargs=kwargs, seed=seed, device="cpu", n_steps=64)


def test_act_equals_sb3_deterministic_action_and_splits_at_the_latent(tmp_path):
    model = _model()
    # Scale the head so that some actions fall outside the bounds and get clipped.
    model.policy.action_net.weight.data.normal_(0.0, 3.0)
    rng = np.random.default_rng(0)
    x = rng.normal(0.0, 3.0, (256, 3)).astype(np.float32)
    expected, _ = model.predict(x, deterministic=True)
    bb = Backbone.from_policy(model.policy)
    assert (bb.obs_dim, bb.latent_dim, bb.action_dim) == (3, 8, 1)
    assert np.any(np.abs(expected) == 2.0)  # clipping exercised
    z = bb.latent(x)
    assert z.shape == (256, 8) and z.dtype == np.float32
    np.testing.assert_allclose(bb.act(x), expected, rtol=0, atol=1e-5)
    np.testing.assert_array_equal(bb.head(z), bb.act(x))
    path = tmp_path / "policy.zip"
    model.save(path)
    np.testing.assert_array_equal(Backbone.load(path).act(x), bb.act(x))


def test_rejects_a_policy_branch_that_is_not_tanh():
    with pytest.raises(ValueError, match="Linear \\+ Tanh"):
        Backbone.from_policy(_model(activation=nn.ReLU).policy)
