"""A CCW-Net on the frozen backbone flies with the backbone's interface and explains its steps."""

import numpy as np
import pytest
import torch

from ccwnet import CCWNet, ConceptSpec, Dataset
from ccwnet.explain import final_references
from pipeline.flying.backbone import Backbone
from pipeline.flying.wrapped import WrappedPolicy

SPEC = ConceptSpec(pairs=(("Lead", "Lag"), ("Climb", "Dive")))


def _policy(head="capsule"):
    rng = np.random.default_rng(0)
    bb = Backbone(
        [(rng.normal(0, 0.3, (8, 24)), np.zeros(8))],
        (rng.normal(0, 0.3, (2, 8)), np.zeros(2)),
        -np.ones(2),
        np.ones(2),
    )
    model = CCWNet(8, SPEC, head, 4, generator=torch.Generator().manual_seed(0))
    return WrappedPolicy(bb, model), rng


def test_wrapped_policy_is_backbone_latent_then_ccwnet():
    policy, rng = _policy()
    x = rng.normal(size=(6, 24)).astype(np.float32)
    np.testing.assert_array_equal(policy.latent(x), policy.backbone.latent(x))
    with torch.no_grad():
        expected = policy.model(torch.as_tensor(policy.backbone.latent(x))).y.numpy()
    np.testing.assert_array_equal(policy.act(x), expected)


def test_a_model_of_another_latent_width_than_the_backbone_is_refused():
    policy, _ = _policy()
    model = CCWNet(9, SPEC, "cbm", 4, generator=torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match=r"reads a latent of width 9, but the backbone gives 8"):
        WrappedPolicy(policy.backbone, model)


def test_explain_against_finite_differences_and_hand_made_interventions():
    policy, rng = _policy()
    model = policy.model
    x = rng.normal(size=(20, 24)).astype(np.float32)
    treatment = rng.random((20, 2)) < 0.5
    # One reference row per treatment group: every match is that row (nearest neighbour).
    groups = np.array([[True, True], [True, False], [False, True], [False, False]])
    x_ref = rng.normal(size=(4, 24)).astype(np.float32)
    refs = final_references(
        model,
        policy.config,
        Dataset.from_numpy(policy.latent(x_ref), x_ref, groups, np.zeros((4, 2))),
    )
    ex = policy.explain(x, treatment, refs, torch.Generator().manual_seed(0))

    with torch.no_grad():
        s = model.preactivations(torch.as_tensor(policy.latent(x))).double()
        c_ref = model(torch.as_tensor(policy.latent(x_ref))).c
        g = lambda pre: model.decode(model.normalize(pre.float())).double()  # noqa: E731
        c = model.normalize(s.float())
        y = model.decode(c)
    # Local effects: the derivative of the action along u_j = s_j / |s_j|, by central differences.
    h = 1e-2
    for j in range(SPEC.num_concepts):
        step = torch.zeros_like(s)
        step[:, j] = h * s[:, j] / s[:, j].norm(dim=-1, keepdim=True)
        with torch.no_grad():
            fd = (g(s + step) - g(s - step)) / (2 * h)
        np.testing.assert_allclose(ex.effects[:, j].numpy(), fd.numpy(), atol=2e-3)
    # Capsule lengths follow the squash: |c| = |s|^2 / (1 + |s|^2).
    sq = (s * s).sum(-1)
    np.testing.assert_allclose(ex.lengths.numpy(), (sq / (1 + sq)).numpy(), atol=1e-5)
    # IE of each pair's active concept: the action minus the action with that pair's blocks
    # taken from the flipped group's one row; zero for the inactive concept.
    for i in range(len(x)):
        for p in range(SPEC.num_pairs):
            flipped = treatment[i].copy()
            flipped[p] = ~flipped[p]
            donor = int(np.flatnonzero((groups == flipped).all(axis=1))[0])
            hybrid = c[i : i + 1].clone()
            hybrid[:, 2 * p : 2 * p + 2] = c_ref[donor, 2 * p : 2 * p + 2]
            with torch.no_grad():
                delta = (y[i] - model.decode(hybrid)[0]).numpy()
            active, inactive = (2 * p, 2 * p + 1) if treatment[i, p] else (2 * p + 1, 2 * p)
            np.testing.assert_allclose(ex.ie[i, active].numpy(), delta, atol=1e-6)
            assert (ex.ie[i, inactive] == 0).all()
            e, d = ex.effects[i, active].numpy(), delta
            cos = e @ d / (np.linalg.norm(e) * np.linalg.norm(d) + 1e-8)
            np.testing.assert_allclose(float(ex.cos[i, active]), cos, atol=1e-5)
    np.testing.assert_allclose(ex.y_hat.numpy(), policy.act(x), atol=1e-6)
    assert (ex.diagnostics["fallback_rate"]) == 1.0  # no neighbour inside the caliper
