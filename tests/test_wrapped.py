"""A CCW-Net on the frozen backbone flies with the backbone's interface and explains its steps."""

import numpy as np
import torch

from ccwnet import CCWNet, ConceptSpec
from ccwnet.train import Dataset, cosine, final_references
from pipeline.backbone import Backbone
from pipeline.wrapped import WrappedPolicy

SPEC = ConceptSpec(pairs=(("Lead", "Lag"), ("Climb", "Dive")))


def _policy(head="capsule"):
    rng = np.random.default_rng(0)
    bb = Backbone([(rng.normal(0, 0.3, (8, 24)), np.zeros(8))],
                  (rng.normal(0, 0.3, (2, 8)), np.zeros(2)), -np.ones(2), np.ones(2))  # fmt: skip
    torch.manual_seed(0)
    return WrappedPolicy(bb, CCWNet(8, SPEC, head, 4)), rng


def test_wrapped_policy_is_backbone_latent_then_ccwnet():
    policy, rng = _policy()
    x = rng.normal(size=(6, 24)).astype(np.float32)
    np.testing.assert_array_equal(policy.latent(x), policy.backbone.latent(x))
    with torch.no_grad():
        expected = policy.model(torch.as_tensor(policy.backbone.latent(x))).y.numpy()
    np.testing.assert_array_equal(policy.act(x), expected)


def test_explain_gives_local_and_interventional_effects_of_each_step():
    policy, rng = _policy()
    x = rng.normal(size=(400, 24)).astype(np.float32)
    treatment = rng.random((400, 2)) < 0.5
    train = Dataset.from_numpy(policy.latent(x), x, treatment, np.zeros((400, 2)))
    refs = final_references(policy.model, policy.config, train)
    ex = policy.explain(x[:50], treatment[:50], refs, torch.Generator().manual_seed(0))
    z = torch.as_tensor(policy.latent(x[:50]))
    out = policy.model(z)
    torch.testing.assert_close(ex.effects, policy.model.local_effects(out.s).detach())
    torch.testing.assert_close(ex.lengths, out.c.norm(dim=-1).detach())
    assert (ex.lengths < 1).all()  # capsule lengths
    torch.testing.assert_close(ex.y_hat, torch.as_tensor(policy.act(x[:50])))
    # IE only for the concepts the treatment makes active; cos as defined.
    active = SPEC.active_mask(torch.as_tensor(treatment[:50]))
    assert torch.equal(ex.active, active)
    assert (ex.ie[~active] == 0).all() and (ex.ie[active].abs().sum(-1) > 0).any()
    torch.testing.assert_close(ex.cos, cosine(ex.effects, ex.ie))
    # The same generator seed gives the same estimates.
    again = policy.explain(x[:50], treatment[:50], refs, torch.Generator().manual_seed(0))
    assert torch.equal(again.ie, ex.ie)
