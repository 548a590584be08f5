"""A CCW-Net on the frozen backbone flies with the backbone's interface."""

import numpy as np
import torch

from ccwnet import CCWNet, ConceptSpec
from pipeline.backbone import Backbone
from pipeline.wrapped import WrappedPolicy


def test_wrapped_policy_is_backbone_latent_then_ccwnet():
    rng = np.random.default_rng(0)
    bb = Backbone([(rng.normal(0, 0.3, (8, 24)), np.zeros(8))],
                  (rng.normal(0, 0.3, (2, 8)), np.zeros(2)), -np.ones(2), np.ones(2))  # fmt: skip
    torch.manual_seed(0)
    model = CCWNet(8, ConceptSpec(pairs=(("Lead", "Lag"), ("Climb", "Dive"))), "capsule", 4)
    policy = WrappedPolicy(bb, model)
    x = rng.normal(size=(6, 24)).astype(np.float32)
    np.testing.assert_array_equal(policy.latent(x), bb.latent(x))
    with torch.no_grad():
        expected = model(torch.as_tensor(bb.latent(x))).y.numpy()
    np.testing.assert_array_equal(policy.act(x), expected)
    explained = policy.explain(x)
    assert explained["scores"].shape == (6, 2) and explained["effects"].shape == (6, 4, 2)
    assert (explained["lengths"] < 1).all()  # capsule lengths
