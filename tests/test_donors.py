"""Donors matched once per dataset: folds, pools in the right groups, shared by every run."""

import pytest
import torch

from ccwnet import Cohort, ConceptSpec, Dataset, TrainConfig
from ccwnet.donors import build_donors
from ccwnet.mediation import effects_from_pool, indirect_from_features, split_decoder
from ccwnet.references import draw_pool, treatment_codes

SPEC = ConceptSpec(pairs=(("Lead", "Lag"), ("Climb", "Dive")))


def _data(n, seed, unlabelled_every=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, 4, generator=g)
    t = torch.stack((x[:, 0] > 0, x[:, 1] > 0), dim=1)
    z = torch.tanh(torch.cat((x, x[:, :2] * x[:, 2:]), dim=1))
    y = torch.tanh(torch.stack((x[:, 0] - 0.5 * x[:, 1], 0.8 * x[:, 1] + 0.2 * x[:, 3]), 1))
    labelled = torch.ones(n, 2, dtype=torch.bool)
    if unlabelled_every:
        labelled[::unlabelled_every, 1] = False
    return Dataset(z, x, t, y, labelled)


def test_folds_halve_the_complete_rows_and_donors_sit_in_the_flipped_group():
    train, val, test = _data(600, 0, unlabelled_every=4), _data(150, 1), _data(120, 2)
    donors = build_donors(train, val, test, caliper=1.5, tau=0.25, pool_size=6, seed=3)
    complete = [i for i in range(600) if i % 4]
    f0, f1 = (f.tolist() for f in donors.folds)
    assert sorted(f0 + f1) == complete and abs(len(f0) - len(f1)) <= 1
    codes = treatment_codes(train.treatment)
    for k, fold in enumerate(donors.folds):
        other = donors.folds[1 - k]
        for p in range(2):
            for part in (donors.train[k].single[p], donors.train[k].both[p]):
                assert part.shape == (len(fold), 6)
                wanted = codes[fold] ^ (1 << p)  # the query's group with pair p flipped
                assert (codes[other[part]] == wanted[:, None]).all()
    for p in range(2):
        val_codes = treatment_codes(val.treatment) ^ (1 << p)
        assert (codes[donors.folds[0][donors.val.single[p]]] == val_codes[:, None]).all()
        whole = torch.tensor(complete)
        test_codes = treatment_codes(test.treatment) ^ (1 << p)
        assert donors.test.single[p].shape == (120, 6)
        assert (codes[whole[donors.test.both[p]]] == test_codes[:, None]).all()


def test_same_seed_same_donors_other_seed_other_folds():
    train, val = _data(400, 0), _data(100, 1)
    a, b, c = (build_donors(train, val, None, 1.5, 0.25, 4, s) for s in (0, 0, 1))
    assert all(torch.equal(x, y) for x, y in zip(a.folds, b.folds, strict=True))
    assert torch.equal(a.train[1].both[0], b.train[1].both[0]) and a.test is None
    assert not torch.equal(a.folds[0], c.folds[0])


def test_a_run_given_shared_donors_equals_the_run_that_matched_them_itself():
    train, val = _data(600, 0), _data(200, 1)
    cfg = TrainConfig(concept_dim=4, hidden=(8,), epochs=3, warmup_epochs=1, batch_size=256)
    donors = build_donors(train, val, None, cfg.caliper, cfg.tau, cfg.pool_size, 0)
    own, shared = Cohort(SPEC, [cfg], train, val), Cohort(SPEC, [cfg], train, val, donors=donors)
    own.fit(), shared.fit()
    for a, b in zip(own.params.values(), shared.params.values(), strict=True):
        assert torch.equal(a, b)
    assert own.histories[0][-1]["val_alignment"] == shared.histories[0][-1]["val_alignment"]
    # The equality above would hold if the trainer ignored `donors` and matched its own with the
    # same seed: donors from another seed must be the ones it aligns with.
    other = build_donors(train, val, None, cfg.caliper, cfg.tau, cfg.pool_size, 1)
    moved = Cohort(SPEC, [cfg], train, val, donors=other)
    moved.fit()
    assert moved.donors is other
    assert moved.histories[0][-1]["val_alignment"] != own.histories[0][-1]["val_alignment"]


def test_donors_for_other_validation_rows_are_refused():
    train, val = _data(400, 0), _data(100, 1)
    donors = build_donors(train, _data(90, 1), None, 1.5, 0.25, 4, 0)
    cfg = TrainConfig(concept_dim=4, hidden=(8,), epochs=2, warmup_epochs=1)
    with pytest.raises(ValueError, match="90 validation rows, not 100"):
        Cohort(SPEC, [cfg], train, val, donors=donors).fit()


def test_a_baseline_computes_no_targets_and_a_causal_run_does():
    train, val = _data(400, 0), _data(100, 1)
    cfg = TrainConfig(concept_dim=4, hidden=(8,), epochs=2, warmup_epochs=1, lambda_align=0.0)
    baseline = Cohort(SPEC, [cfg], train, val)
    baseline.fit()
    assert baseline.targets is None and baseline.histories[0][-1]["overlap_coverage"] > 0.5
    causal = Cohort(SPEC, [TrainConfig(**{**cfg.__dict__, "lambda_align": 0.05})], train, val)
    causal.fit()
    assert causal.targets.shape == (1, 400, 4, 2)


def test_indirect_effects_alone_equal_those_of_the_full_estimate():
    train = _data(300, 0)
    from ccwnet.donors import matching_set

    ref = matching_set(train.x, train.treatment, 1.5, 0.25)
    pool = draw_pool(ref, train.x[:50], train.treatment[:50], 8, torch.Generator().manual_seed(0))
    mediators = torch.randn(300, 4, 3, generator=torch.Generator().manual_seed(1))
    decoder = lambda m: torch.tanh(m.sum(dim=(1, 2))[:, None] * torch.tensor([1.0, -0.5]))  # noqa: E731
    args = (SPEC, decoder, mediators, train.treatment[:50], mediators[:50], pool, 8)
    full = effects_from_pool(*args)
    features, combine = split_decoder(decoder, mediators)
    alone = indirect_from_features(
        SPEC, combine, features(mediators), train.treatment[:50], features(mediators[:50]), pool, 8
    )
    assert torch.equal(alone, full.ie)  # all 8 pool donors: no sampling
