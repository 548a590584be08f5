"""Interventional effects on a synthetic structural causal model with known answers."""

import pytest
import torch

from ccwnet import ConceptSpec
from ccwnet.mediation import interventional_effects
from ccwnet.references import DIAGNOSTICS, ReferenceSet, summarize, treatment_codes

SPEC = ConceptSpec(pairs=(("A", "a"), ("B", "b")))
D = 2  # concept dimension
A_VEC = torch.tensor([1.0, -0.5])  # shift of the active block of a pair
B_VEC = torch.tensor([0.8, 0.6])  # how the pair's blocks follow their confounder


def _scm(n, seed):
    """Confounded treatments, mediators that depend on treatment and C, and no direct path."""
    g = torch.Generator().manual_seed(seed)
    C = torch.randn(n, 3, generator=g, dtype=torch.float64)
    L = torch.rand(n, generator=g, dtype=torch.float64) < torch.sigmoid(2.0 * C[:, 0])
    K = torch.rand(n, generator=g, dtype=torch.float64) < torch.sigmoid(-1.5 * C[:, 1])
    T = torch.stack((L, K), dim=1)
    M = torch.zeros(n, 4, D, dtype=torch.float64)
    for p, conf in ((0, C[:, 0]), (1, C[:, 1])):
        on = T[:, p : p + 1].double()
        base = conf[:, None] * B_VEC
        M[:, 2 * p] = on * A_VEC + base
        M[:, 2 * p + 1] = (1 - on) * A_VEC + base
    M += 0.01 * torch.randn(M.shape, generator=g, dtype=torch.float64)
    return C, T, M


W = torch.randn(4 * D, 2, generator=torch.Generator().manual_seed(7), dtype=torch.float64)


def linear(m):
    return m.reshape(len(m), -1) @ W


def interacting(m):  # a product of the Lead and Climb blocks: effects that do not add up
    return linear(m) + 2.0 * (m[:, 0] * m[:, 2]).sum(-1, keepdim=True)


def _true_delta(p, T):
    """Closed form: swapping pair p moves A_VEC from the active block to the other one."""
    shift = torch.zeros(len(T), 4, D, dtype=torch.float64)
    sign = torch.where(T[:, p], 1.0, -1.0).double()[:, None]
    shift[:, 2 * p] = sign * A_VEC
    shift[:, 2 * p + 1] = -sign * A_VEC
    return shift


@pytest.fixture(scope="module")
def data():
    return _scm(20_000, seed=1), _scm(400, seed=2)


def _pair_error(eff, T, p):
    """Mean |IE estimate - truth| / mean |truth| over queries, for pair p's active concept."""
    truth = linear(_true_delta(p, T))  # Y_obs - Y_swap = W . (M_obs - M_swap)
    active = 2 * p + (~T[:, p]).long()
    est = eff.ie[torch.arange(len(T)), active]
    inactive = 2 * p + T[:, p].long()
    assert (eff.ie[torch.arange(len(T)), inactive] == 0).all()
    return ((est - truth).norm(dim=1).mean() / truth.norm(dim=1).mean()).item()


@pytest.mark.parametrize(("tau", "tolerance"), [(0.25, 0.4), (0.05, 0.2)])
def test_linear_decoder_recovers_known_effects_and_naive_does_not(data, tau, tolerance):
    # With the paper's bandwidth (tau = 0.25) the kernel's width and the confounding give a
    # bias of ~30% (the donors near C* lean towards where their group is denser); it shrinks
    # with the bandwidth, as a consistent estimator's should.
    ref, (C, T, M) = data
    reference = ReferenceSet.build(*ref, tau=tau)
    eff = interventional_effects(
        SPEC, linear, reference, C, T, M, samples=32, generator=torch.Generator().manual_seed(0)
    )
    Tr, y = reference.treatment, linear(reference.mediators)
    for p in (0, 1):
        err = _pair_error(eff, T, p)
        assert err < tolerance, f"pair {p}: relative error {err:.3f}"
        naive = y[Tr[:, p]].mean(0) - y[~Tr[:, p]].mean(0)  # unmatched group contrast
        true_mean = linear(_true_delta(p, torch.ones(1, 2, dtype=torch.bool)))[0]
        assert (naive - true_mean).norm() / true_mean.norm() > 3 * err
    # Additive: no interaction beyond the Monte Carlo noise of independent draws.
    assert eff.ie_mu.abs().mean() < 0.1 * eff.te.abs().mean()
    d = eff.diagnostics
    assert d["coverage"] == 1.0 and d["fallback_rate"] == 0.0 and d["ess"] > 2


def test_interaction_decoder_shows_the_known_residual(data):
    ref, (C, T, M) = data
    eff = interventional_effects(
        SPEC,
        interacting,
        ReferenceSet.build(*ref),
        C,
        T,
        M,
        samples=8,
        generator=torch.Generator().manual_seed(0),
    )
    # Y_L + Y_C - Y_obs - Y_both = -2 <dm0, dm2> for the product term of blocks 0 and 2.
    truth = -2.0 * (_true_delta(0, T)[:, 0] * _true_delta(1, T)[:, 2]).sum(-1)
    assert ((eff.ie_mu[:, 0] * truth) > 0).double().mean() > 0.95
    ratio = (eff.ie_mu[:, 0] * truth.sign()).mean() / truth.abs().mean()
    assert abs(ratio - 1.0) < 0.05
    assert eff.phi_mu.abs().mean() > 0.05


def test_diagnostics_match_hand_counts_and_fallback():
    # Group (False,) holds rows at 0, 1, 10; group (True,) rows at 0 and 4 (one covariate).
    C = torch.tensor([[0.0], [1.0], [10.0], [0.0], [4.0]], dtype=torch.float64)
    T = torch.tensor([[False], [False], [False], [True], [True]])
    M = torch.arange(5, dtype=torch.float64).reshape(5, 1, 1).expand(5, 2, 1).clone()
    ref = ReferenceSet.build(C, T, M, caliper=0.5, tau=0.25)
    assert treatment_codes(T).tolist() == [0, 0, 0, 1, 1]
    # Group 0: mean 11/3, std 4.497; standardised distances from a query at 0 to its rows.
    m = ref.match(
        torch.tensor([[0.0]], dtype=torch.float64),
        0,
        samples=4,
        generator=torch.Generator().manual_seed(0),
    )
    sd = C[:3].std(unbiased=False).item()
    expect = torch.tensor([0.0, 1.0, 100.0], dtype=torch.float64) / sd**2
    assert m.accepts.item() == int((expect <= 0.25).sum())  # rows at 0 and 1
    w = torch.softmax(-expect[:2] / (2 * 0.25**2), 0)
    assert m.ess.item() == pytest.approx(1.0 / (w * w).sum().item())
    # A query far from every row of group 1 falls back to its nearest row (index 4).
    far = ref.match(torch.tensor([[50.0]], dtype=torch.float64), 1, samples=3)
    assert far.accepts.item() == 0 and far.donors.tolist() == [[4, 4, 4]] and far.ess.item() == 1
    # Accepts as the paper counts them: the eligible share of the target group (2 of 3 rows).
    assert m.group_size == 3 and summarize([m])["accepts_fraction"] == pytest.approx(2 / 3)
    assert summarize([m, far])["accepts_fraction"] == pytest.approx((2 / 3 + 0 / 2) / 2)
    assert summarize([m, far])["accepts_per_sample"] == pytest.approx(1.0)
    one_pair = ConceptSpec(pairs=(("A", "a"),))
    eff = interventional_effects(
        one_pair,
        lambda x: x.sum(dim=(1, 2))[:, None],
        ref,
        torch.tensor([[50.0]], dtype=torch.float64),
        torch.tensor([[False]]),
        M[:1],
        samples=3,
    )
    assert eff.diagnostics["fallback_rate"] == 1.0 and eff.diagnostics["coverage"] == 0.0
    assert tuple(eff.diagnostics) == DIAGNOSTICS  # the names every table's columns are built from


def test_empty_group_is_a_clear_error():
    with pytest.raises(ValueError, match="group 1 has no reference rows"):
        ReferenceSet.build(
            torch.zeros(3, 1), torch.zeros(3, 1, dtype=torch.bool), torch.zeros(3, 2, 1)
        )


def test_pooled_fast_path_agrees_with_direct_draws(data):
    from ccwnet.mediation import effects_from_pool
    from ccwnet.references import draw_pool

    ref, (C, T, M) = data
    reference = ReferenceSet.build(*ref)
    direct = interventional_effects(
        SPEC, linear, reference, C, T, M, samples=8, generator=torch.Generator().manual_seed(3)
    )
    pool = draw_pool(reference, C, T, size=64, generator=torch.Generator().manual_seed(4))
    assert pool.single[0].shape == (len(C), 64)
    for key in ("coverage", "fallback_rate"):  # matching on C alone: the same support
        assert pool.diagnostics[key] == direct.diagnostics[key]
    assert pool.diagnostics["ess"] == pytest.approx(direct.diagnostics["ess"])
    gen = torch.Generator().manual_seed(5)
    fast = effects_from_pool(
        SPEC, linear, reference.mediators, T, M, pool, samples=8, generator=gen
    )
    for p in (0, 1):
        assert abs(_pair_error(fast, T, p) - _pair_error(direct, T, p)) < 0.05
    # Mediators re-read from a "new model" flow through the same matches.
    shifted = effects_from_pool(SPEC, linear, reference.mediators + 1.0, T, M + 1.0, pool, 8, gen)
    assert torch.allclose(shifted.ie.abs().mean(), fast.ie.abs().mean(), rtol=0.05)
    assert shifted.diagnostics == pool.diagnostics


def test_intervening_on_a_pair_moves_the_action_by_the_known_effect(data):
    """Flying the swap: Y_obs - Y_{p<-flipped} is pair p's known effect; swapping a pair to the
    concept it already has changes the action only by the donors' noise."""
    from ccwnet.mediation import intervene
    from ccwnet.references import References

    ref, (C, T, M) = data
    references = References(ReferenceSet.build(*ref, tau=0.05), linear)
    for p in (0, 1):
        flipped = T.clone()
        flipped[:, p] = ~T[:, p]
        y = intervene(
            SPEC,
            references,
            C,
            M,
            flipped,
            p,
            samples=32,
            generator=torch.Generator().manual_seed(p),
        )
        truth = linear(_true_delta(p, T))
        err = ((linear(M) - y - truth).norm(dim=1).mean() / truth.norm(dim=1).mean()).item()
        assert err < 0.2, f"pair {p}: relative error {err:.3f}"
        same = intervene(SPEC, references, C, M, T, p, samples=32)
        assert (linear(M) - same).norm(dim=1).mean() < 0.2 * truth.norm(dim=1).mean()


def _kernel_draws(ref, queries, uniforms, caliper, tau):
    """The matching written out in torch: weights over the caliper (nearest row when none),
    then each uniform's first row whose cumulative weight exceeds it."""
    dist = ((queries[:, None, :] - ref[None]) ** 2).mean(-1)
    eligible = dist <= caliper**2
    logw = (-dist / (2 * tau**2)).masked_fill(~eligible, float("-inf"))
    none = ~eligible.any(1)
    logw[none, dist[none].argmin(1)] = 0.0
    w = torch.softmax(logw, 1)
    draws = torch.searchsorted(w.cumsum(1), uniforms * w.sum(1, keepdim=True), right=True)
    return draws.clamp_max(len(ref) - 1), eligible.sum(1), 1.0 / (w * w).sum(1)


def test_compiled_matching_draws_the_kernels_inverse_cdf_on_any_thread_count():
    from ccwnet.matching import match_rows

    g = torch.Generator().manual_seed(11)
    ref = torch.randn(700, 3, generator=g, dtype=torch.float64)
    queries = torch.randn(90, 3, generator=g, dtype=torch.float64) * 1.5
    queries[0] = 40.0  # beyond every row's caliper: the nearest-row fallback
    uniforms = torch.rand(90, 16, generator=g, dtype=torch.float64)
    want, accepts, ess = _kernel_draws(ref, queries, uniforms, caliper=1.0, tau=0.25)
    runs = [
        match_rows(ref.numpy(), queries.numpy(), uniforms.numpy(), 1.0, 0.25, threads)
        for threads in (1, 2)
    ]
    for a, b in zip(*runs, strict=True):
        assert (a == b).all() or (
            torch.isnan(torch.from_numpy(a)) == torch.isnan(torch.from_numpy(b))
        ).all()
    draws, got_accepts, got_ess, closest, kept = (torch.from_numpy(x) for x in runs[0])
    # A uniform within rounding of a cumulative weight may land on either side: all but a few.
    assert (draws == want).double().mean() > 0.999
    # torch.multinomial with replacement inverts the same uniforms of the same generator.
    dist = ((queries[:, None, :] - ref[None]) ** 2).mean(-1)
    some = (dist <= 1.0).any(1)  # queries with a row in the caliper (multinomial needs a weight)
    w = torch.softmax((-dist[some] / 0.125).masked_fill(dist[some] > 1.0, float("-inf")), 1)
    multinomial = torch.multinomial(
        w, 16, replacement=True, generator=torch.Generator().manual_seed(3)
    )
    same_stream = torch.rand(
        int(some.sum()), 16, generator=torch.Generator().manual_seed(3), dtype=torch.float64
    )
    ours = match_rows(ref.numpy(), queries[some].numpy(), same_stream.numpy(), 1.0, 0.25, 1)[0]
    assert (torch.from_numpy(ours) == multinomial).double().mean() > 0.999
    assert (draws[0] == ((ref - 40.0) ** 2).sum(1).argmin()).all() and got_accepts[0] == 0
    assert torch.equal(got_accepts, accepts) and torch.allclose(got_ess, ess, rtol=1e-12)
    inside = torch.where(dist <= 1.0, dist, float("inf")).min(1).values
    assert torch.equal(torch.isinf(closest), torch.isinf(inside))
    assert torch.allclose(closest, inside, rtol=1e-14)
    # The quantiles' sample: every 8th query's distances at every ceil(700 / 256) = 3rd row.
    sample = dist[::8, ::3]
    assert torch.allclose(kept.sort().values, sample[sample <= 1.0].sort().values, rtol=1e-14)


def test_matching_draws_follow_the_kernels_weights():
    """Two rows at known distances from the query: draws split as exp(-D / 2 tau^2) says."""
    C = torch.tensor([[0.0], [1.0], [-1.0]], dtype=torch.float64)
    T = torch.tensor([[True], [True], [False]])
    ref = ReferenceSet.build(C, T, torch.zeros(3, 2, 1, dtype=torch.float64), caliper=5.0, tau=1.0)
    # Group 1 (rows at 0 and 1) standardises to -1 and 1, the query at 0.25 to -0.5.
    q = torch.tensor([[0.25]], dtype=torch.float64)
    m = ref.match(q, 1, samples=20_000, generator=torch.Generator().manual_seed(0))
    d = torch.tensor([(-0.5 + 1.0) ** 2, (-0.5 - 1.0) ** 2], dtype=torch.float64)
    w = torch.softmax(-d / 2.0, 0)
    share = (m.donors == 0).double().mean()
    assert abs(share - w[0]) < 4 * (w[0] * w[1] / 20_000) ** 0.5
    assert set(m.donors.unique().tolist()) == {0, 1}


@pytest.mark.parametrize("head", ["cbm", "capsule", "attention"])
def test_intervening_reads_only_the_drawn_donors_features(data, head):
    """The swap through a head's frozen decoder equals its hybrids built from the features of
    the whole reference set, for the same draws."""
    from ccwnet import CCWNet
    from ccwnet.mediation import _hybrid_mean, intervene, split_decoder
    from ccwnet.references import References, draw_from

    ref, (C, T, M) = data
    reference = ReferenceSet.build(*ref, tau=0.05)
    net = CCWNet(
        3, SPEC, head, concept_dim=D, hidden=(8,), generator=torch.Generator().manual_seed(3)
    ).double()
    decoder = net.frozen_decoder()
    flipped = T[:50].clone()
    flipped[:, 1] = ~flipped[:, 1]
    got = intervene(
        SPEC,
        References(reference, decoder),
        C[:50],
        M[:50],
        flipped,
        1,
        samples=16,
        generator=torch.Generator().manual_seed(4),
    )
    donors, _ = draw_from(
        reference, C[:50], treatment_codes(flipped), 16, torch.Generator().manual_seed(4)
    )
    features, combine = split_decoder(decoder, M[:50])
    want = _hybrid_mean(SPEC, combine, features(M[:50]), features(reference.mediators), {1: donors})
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
