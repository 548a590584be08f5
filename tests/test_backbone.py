"""The frozen backbone reproduces the SB3 policy's deterministic action, split at the latent,
and loads a policy.zip without unpickling anything."""

import io
import os
import zipfile

import gymnasium
import numpy as np
import pytest
import torch
import torch.nn as nn
from stable_baselines3 import PPO

from aircraft.trail_env import OBSERVATION_NAMES
from pipeline.config import ExpertConfig
from pipeline.flying.backbone import Backbone
from pipeline.infra.artifacts import ArtifactError


class _Boxes(gymnasium.Env):
    """The trail task's spaces without its simulator: its observations, 2 actions in [-1, 1]."""

    observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (len(OBSERVATION_NAMES),), np.float32)
    action_space = gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(len(OBSERVATION_NAMES), np.float32), {}

    def step(self, action):
        return np.zeros(len(OBSERVATION_NAMES), np.float32), 0.0, True, False, {}


def _model(env=None, activation=nn.Tanh, seed=3):
    env = env or gymnasium.make("Pendulum-v1")  # bounds +-2: the clipping is not the unit box
    kwargs = {"net_arch": {"pi": [16, 8], "vf": [8]}, "activation_fn": activation}
    return PPO("MlpPolicy", env, policy_kwargs=kwargs, seed=seed, device="cpu", n_steps=64)


EXPERT = ExpertConfig(hidden=(16,), latent_dim=8)


def test_act_equals_sb3_deterministic_action_and_splits_at_the_latent():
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


@pytest.fixture
def saved(tmp_path):
    model = _model(_Boxes())
    model.policy.action_net.weight.data.normal_(0.0, 3.0)
    path = tmp_path / "policy.zip"
    model.save(path)
    return model, path


def test_load_reads_the_tensors_alone_and_acts_as_sb3(saved):
    model, path = saved
    x = np.random.default_rng(1).normal(0.0, 3.0, (128, len(OBSERVATION_NAMES))).astype(np.float32)
    expected, _ = model.predict(x, deterministic=True)
    loaded = Backbone.load(path, EXPERT)
    np.testing.assert_allclose(loaded.act(x), expected, rtol=0, atol=1e-5)
    np.testing.assert_array_equal(loaded.act(x), Backbone.from_policy(model.policy).act(x))


def test_load_checks_the_recorded_architecture(saved):
    _, path = saved
    with pytest.raises(
        ArtifactError, match=r"has layers \(16, 8\), but the expert stage recorded \(32, 8\)"
    ):
        Backbone.load(path, ExpertConfig(hidden=(32,), latent_dim=8))


class _Payload:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_load_refuses_a_pickle_payload_and_never_runs_it(saved, tmp_path):
    _, path = saved
    marker = tmp_path / "ran"
    buffer = io.BytesIO()
    torch.save({"mlp_extractor.policy_net.0.weight": _Payload(marker)}, buffer)
    planted = tmp_path / "planted.zip"
    with zipfile.ZipFile(path) as src, zipfile.ZipFile(planted, "w") as dst:
        for name in src.namelist():
            dst.writestr(name, buffer.getvalue() if name == "policy.pth" else src.read(name))
    with pytest.raises(ArtifactError, match="refused, since loading them could run code"):
        Backbone.load(planted, EXPERT)
    assert not marker.exists()


def test_load_of_a_truncated_zip_is_one_line(saved):
    _, path = saved
    path.write_bytes(path.read_bytes()[:300])
    with pytest.raises(
        ArtifactError, match=r"not a complete expert policy .*remake it: make expert"
    ):
        Backbone.load(path, EXPERT)


def test_rejects_a_policy_branch_that_is_not_tanh():
    with pytest.raises(ValueError, match="Linear \\+ Tanh"):
        Backbone.from_policy(_model(activation=nn.ReLU).policy)


def test_latent_layers_lay_hidden_layers_side_by_side_and_the_head_reads_the_last():
    model = _model()
    model.policy.action_net.weight.data.normal_(0.0, 3.0)
    x = np.random.default_rng(2).normal(0.0, 3.0, (64, 3)).astype(np.float32)
    expected, _ = model.predict(x, deterministic=True)
    net = model.policy.mlp_extractor.policy_net
    with torch.no_grad():
        first = net[1](net[0](torch.as_tensor(x))).numpy()  # the first hidden layer, by hand
        last = net(torch.as_tensor(x)).numpy()
    bb = Backbone.from_policy(model.policy, latent_layers=(0, -1))
    assert bb.latent_dim == 16 + 8 and bb.latent_layers == (0, 1)
    z = bb.latent(x)
    np.testing.assert_allclose(z[:, :16], first, rtol=0, atol=1e-6)
    np.testing.assert_allclose(z[:, 16:], last, rtol=0, atol=1e-6)
    np.testing.assert_allclose(bb.head(z), expected, rtol=0, atol=1e-5)
    np.testing.assert_array_equal(bb.act(x), Backbone.from_policy(model.policy).act(x))


@pytest.mark.parametrize("layers", [(0,), (), (2,), (-3, -1), (1, -1)])
def test_latent_layers_without_the_last_or_out_of_range_are_refused(saved, layers):
    _, path = saved
    with pytest.raises(ValueError, match="latent_layers must name"):
        Backbone.load(path, EXPERT, latent_layers=layers)


def test_random_bytes_as_policy_pth_are_named_as_such_not_as_code(saved, tmp_path):
    _, path = saved
    words = r"policy\.pth: not a model file: its bytes are not a torch archive"
    for seed in range(8):  # whatever the bytes (torch itself fails on them in several ways)
        planted = tmp_path / f"random{seed}.zip"
        noise = np.random.default_rng(seed).bytes(2000)
        with zipfile.ZipFile(path) as src, zipfile.ZipFile(planted, "w") as dst:
            for name in src.namelist():
                dst.writestr(name, noise if name == "policy.pth" else src.read(name))
        with pytest.raises(ArtifactError, match=words):
            Backbone.load(planted, EXPERT)
