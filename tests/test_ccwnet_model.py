"""CCW-Net heads: shapes, decode(normalize(s)) = forward, local effects vs finite differences."""

import pytest
import torch

from ccwnet import HEADS, CCWNet, ConceptSpec
from ccwnet.model import Stack, squash, squash_jvp

SPEC = ConceptSpec(pairs=(("Lead", "Lag"), ("Climb", "Dive")))


def _net(head, seed=0):
    torch.manual_seed(seed)
    return CCWNet(latent_dim=6, spec=SPEC, head=head, concept_dim=4, hidden=(8,)).double()


def test_spec_blocks_and_mask():
    assert SPEC.names == ("Lead", "Lag", "Climb", "Dive") and SPEC.num_concepts == 4
    mask = SPEC.active_mask(torch.tensor([[True, False], [False, True]]))
    assert mask.tolist() == [[True, False, False, True], [False, True, True, False]]
    with pytest.raises(ValueError):
        ConceptSpec(pairs=(("A", "A"),))


@pytest.mark.parametrize("head", HEADS)
def test_forward_shapes_and_decoder_split(head):
    net = _net(head)
    z = torch.randn(5, 6, dtype=torch.float64)
    s, c, y = net(z)
    assert s.shape == c.shape == (5, 4, 4) and y.shape == (5, 2)
    torch.testing.assert_close(net.decode(net.normalize(s)), y, rtol=0, atol=0)
    assert (y.abs() < 1).all()


@pytest.mark.parametrize("head", HEADS)
def test_local_effects_match_central_differences(head):
    net = _net(head)
    s = torch.randn(3, 4, 4, dtype=torch.float64)
    effects = net.local_effects(s)
    assert effects.shape == (3, 4, 2)
    f = lambda x: net.decode(net.normalize(x))  # noqa: E731
    h = 1e-6
    for j in range(4):
        u = torch.zeros_like(s)
        u[:, j] = s[:, j] / (s[:, j].norm(dim=-1, keepdim=True) + 1e-8)
        fd = (f(s + h * u) - f(s - h * u)) / (2 * h)
        torch.testing.assert_close(effects[:, j], fd, rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("head", HEADS)
def test_alignment_gradient_matches_finite_differences(head):
    net = _net(head)
    z = torch.randn(4, 6, dtype=torch.float64)
    target = torch.randn(4, 4, 2, dtype=torch.float64)

    def loss():
        eff = net.local_effects(net(z).s)
        cos = (eff * target).sum(-1) / (eff.norm(dim=-1) * target.norm(dim=-1) + 1e-8)
        return (1 - cos).sum()

    param = next(p for name, p in net.named_parameters() if name.startswith("concepts.0"))
    (grad,) = torch.autograd.grad(loss(), param)
    h = 1e-6
    for idx in [(0, 0), (3, 2), (7, 5)]:
        with torch.no_grad():
            param[idx] += h
            up = loss().item()
            param[idx] -= 2 * h
            down = loss().item()
            param[idx] += h
        assert abs(grad[idx].item() - (up - down) / (2 * h)) < 1e-5 * max(
            1.0, abs(grad[idx].item())
        )


def test_squash_is_safe_at_zero_and_below_one():
    s = torch.zeros(2, 3, requires_grad=True)
    out = squash(s)
    out.sum().backward()
    assert torch.isfinite(s.grad).all() and (out == 0).all()
    assert squash(torch.full((1, 3), 100.0)).norm() < 1.0


@pytest.mark.parametrize("head", HEADS)
def test_concept_loss_and_scores(head):
    net = _net(head)
    z = torch.randn(16, 6, dtype=torch.float64)
    treatment = torch.rand(16, 2) < 0.5
    opt = torch.optim.Adam(net.parameters(), lr=0.05)
    for _ in range(150):
        s, c, _ = net(z)
        loss = net.concept_loss(s, c, treatment)
        opt.zero_grad()
        loss.backward()
        opt.step()
    s, c, _ = net(z)
    assert ((net.concept_scores(s, c) > 0) == treatment).all()  # it can fit the labels


def _reverse_mode_effects(net, s, create_graph=False):
    """Delta a_j by vector-Jacobian products of each action through autograd, block by block;
    create_graph: through s's own graph, differentiable in the weights (a double backward)."""
    if not create_graph:
        s = s.detach().requires_grad_(True)
    y = net.decode(net.normalize(s))
    u = s / (s.norm(dim=-1, keepdim=True) + 1e-8)
    grads = [
        torch.autograd.grad(y[:, a].sum(), s, create_graph=create_graph, retain_graph=True)[0]
        for a in range(y.shape[1])
    ]
    return torch.stack([(g * u).sum(-1) for g in grads], dim=-1)


@pytest.mark.parametrize("head", HEADS)
def test_forward_mode_effects_equal_reverse_mode_and_come_with_the_action(head):
    net = _net(head)
    z = torch.randn(9, 6, dtype=torch.float64)
    out = net(z)
    y, effects = net.stack().decode_with_effects(out.s.unsqueeze(0))
    torch.testing.assert_close(y[0], out.y, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(
        effects[0], _reverse_mode_effects(net, out.s), rtol=1e-10, atol=1e-12
    )
    torch.testing.assert_close(net.local_effects(out.s), effects[0], rtol=0, atol=0)


@pytest.mark.parametrize("head", HEADS)
def test_active_concepts_effects_are_the_full_effects_on_active_blocks_and_zero_elsewhere(head):
    """With the treatment, the effects of each pair's active block only (the capsule head then
    routes P tangents, not J): their values and the weights' gradient through them equal the
    full effects masked."""
    net = _net(head)
    z = torch.randn(23, 6, dtype=torch.float64)
    treatment = torch.rand(1, 23, 2, generator=torch.Generator().manual_seed(1)) < 0.5
    target = torch.randn(1, 23, 4, 2, dtype=torch.float64)
    mask = SPEC.active_mask(treatment[0]).view(1, 23, 4, 1).double()
    one_hot = torch.nn.functional.one_hot(SPEC.active_blocks(treatment[0]), 4).sum(-2).bool()
    assert torch.equal(one_hot, SPEC.active_mask(treatment[0]))  # the active blocks, by index
    params = list(net.parameters())
    stack = net.stack()

    def run(active):
        s = stack.preactivations(z)
        y, eff = stack.decode_with_effects(s, None, treatment if active else None)
        eff = eff if active else eff * mask
        return (
            y,
            eff,
            torch.autograd.grad((eff * target).sum() + y.sum(), params, allow_unused=True),
        )

    (y, got, got_grads), (want_y, want, want_grads) = run(True), run(False)
    torch.testing.assert_close(y, want_y, rtol=0, atol=0)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-14)
    assert (got[mask.expand_as(got) == 0] == 0).all()
    for g, w in zip(got_grads, want_grads, strict=True):
        if w is None:
            assert g is None or not g.any()
        else:
            torch.testing.assert_close(g, w, rtol=1e-10, atol=1e-13)


@pytest.mark.parametrize("head", HEADS)
def test_alignment_gradient_of_forward_mode_equals_double_backward(head):
    """The weights' gradient through the effects: one backward pass here, two with autograd's
    vector-Jacobian products (create_graph); the same numbers."""
    net = _net(head)
    z = torch.randn(6, 6, dtype=torch.float64)
    target = torch.randn(6, 4, 2, dtype=torch.float64)
    params = list(net.parameters())

    def grads(effects_of):
        s = net(z).s
        loss = (effects_of(s) * target).sum()
        return torch.autograd.grad(loss, params, allow_unused=True)

    double_backward = lambda s: _reverse_mode_effects(net, s, create_graph=True)  # noqa: E731
    for got, want in zip(grads(net.local_effects), grads(double_backward), strict=True):
        if want is None:
            assert got is None or not got.any()
        else:
            torch.testing.assert_close(got, want, rtol=1e-9, atol=1e-12)


def test_squash_jvp_matches_central_differences():
    g = torch.Generator().manual_seed(0)
    s = torch.randn(5, 3, generator=g, dtype=torch.float64)
    s[0] = 0.0  # the origin: g'(0) is finite thanks to eps
    ds = torch.randn(2, 5, 3, generator=g, dtype=torch.float64)  # two tangents at once
    v, dv = squash_jvp(s, ds)
    torch.testing.assert_close(v, squash(s), rtol=0, atol=0)
    h = 1e-6
    fd = (squash(s + h * ds) - squash(s - h * ds)) / (2 * h)
    torch.testing.assert_close(dv[:, 1:], fd[:, 1:], rtol=1e-6, atol=1e-9)
    with pytest.raises(ValueError):
        squash_jvp(s, ds, dim=1)


@pytest.mark.parametrize("head", HEADS)
def test_a_stack_of_members_computes_what_each_member_computes_alone(head):
    from ccwnet.model import Stack

    nets = [
        CCWNet(
            6, SPEC, head, concept_dim=4, hidden=(8, 5), generator=torch.Generator().manual_seed(s)
        ).double()
        for s in range(3)
    ]
    stack = Stack(
        SPEC,
        nets[0].settings,
        {
            k: torch.stack([dict(n.named_parameters())[k] for n in nets])
            for k, _ in nets[0].named_parameters()
        },
    )
    g = torch.Generator().manual_seed(1)
    own = torch.randn(3, 7, 6, generator=g, dtype=torch.float64)  # each member its own rows
    shared = torch.randn(7, 6, generator=g, dtype=torch.float64)  # rows every member reads
    t = torch.rand(3, 7, 2, generator=g) < 0.5
    labelled = torch.rand(3, 7, 2, generator=g) < 0.7
    for z in (own, shared):
        out = stack(z)
        effects = stack.local_effects(out.s)
        loss = stack.concept_loss(out.s, out.c, t, labelled)
        for m, net in enumerate(nets):
            mine = net(z[m] if z.dim() == 3 else z)
            for got, want in zip(out, mine, strict=True):
                torch.testing.assert_close(got[m], want, rtol=1e-12, atol=1e-12)
            torch.testing.assert_close(effects[m], net.local_effects(mine.s))
            torch.testing.assert_close(loss[m], net.concept_loss(mine.s, mine.c, t[m], labelled[m]))


@pytest.mark.parametrize("head", HEADS)
def test_the_head_is_its_block_features_combined(head):
    """Swapping a block's features is swapping the block: what the hybrids rely on."""
    net = _net(head)
    stack = net.stack()
    c = net.normalize(torch.randn(1, 5, 4, 4, dtype=torch.float64))
    f = stack.features(c)
    torch.testing.assert_close(stack.combine(f), stack.decode(c), rtol=0, atol=0)
    donor = net.normalize(torch.randn(1, 5, 4, 4, dtype=torch.float64))
    swapped_c, swapped_f = c.clone(), f.clone()
    swapped_c[:, :, 2:] = donor[:, :, 2:]
    swapped_f[:, :, 2:] = stack.features(donor)[:, :, 2:]
    torch.testing.assert_close(stack.combine(swapped_f), stack.decode(swapped_c))
    # The attention head's features are exactly its written-out keys, values and query.
    if head == "attention":
        keys, values = net.K(c[0]), net.V(c[0])
        scores = torch.einsum("ad,bjd->bja", net.q, keys) / 2.0
        torch.testing.assert_close(f[0, ..., :2], scores)
        torch.testing.assert_close(f[0, ..., 2:], torch.einsum("ad,bjd->bja", net.w_out, values))


@pytest.mark.parametrize("head", ["cbm", "attention"])
def test_the_logit_scale_multiplies_the_block_means_of_the_concept_logits(head):
    g = torch.Generator().manual_seed(0)
    model = CCWNet(6, SPEC, head, concept_dim=4, hidden=(8,), logit_scale=7.0).double()
    out = model(torch.randn(32, 6, generator=g, dtype=torch.float64))
    t = torch.rand(32, 2, generator=g) > 0.5
    means = out.s.mean(dim=-1) * 7.0
    logits = torch.stack((means[:, SPEC.first_blocks], means[:, SPEC.second_blocks]), -1)
    expected = torch.nn.functional.cross_entropy(logits.reshape(-1, 2), (~t).long().reshape(-1))
    assert model.concept_loss(out.s, out.c, t).item() == pytest.approx(expected.item(), rel=1e-12)
    assert torch.equal(model.concept_scores(out.s, out.c) > 0, (logits[..., 0] > logits[..., 1]))
    assert model.settings["logit_scale"] == 7.0
    with pytest.raises(ValueError, match="logit_scale"):
        CCWNet(6, SPEC, head, logit_scale=0.0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("rows", [1, 300])  # within one tile of the compiled path, and over two
def test_compiled_routing_without_grad_equals_the_autograd_path(dtype, rows, monkeypatch):
    import ccwnet.model

    calls = []
    compiled = ccwnet.model.route_rows
    monkeypatch.setattr(ccwnet.model, "route_rows", lambda *a: calls.append(1) or compiled(*a))
    net = CCWNet(
        6,
        SPEC,
        "capsule",
        concept_dim=4,
        hidden=(8,),
        capsules=3,
        generator=torch.Generator().manual_seed(3),
    ).to(dtype)
    stack = net.stack()
    g = torch.Generator().manual_seed(4)
    c = net.normalize(3.0 * torch.randn(1, rows, 4, 4, dtype=dtype, generator=g))
    f = stack.features(c)
    with torch.enable_grad():
        want = stack.combine(f).detach()  # the torch path: its weights require grad
    assert not calls
    with torch.no_grad():
        got = stack.combine(f)
    assert len(calls) == 1  # and this the compiled one
    assert got.dtype == dtype and got.shape == (1, rows, 2)
    tol = 1e-12 if dtype == torch.float64 else 2e-6
    torch.testing.assert_close(got, want, rtol=tol, atol=tol)


@pytest.mark.parametrize("head", HEADS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize(
    "draws", [5, 32, 100]
)  # capsule tiles of 12 queries, of 2, and over 64 lanes
def test_compiled_hybrid_mean_equals_the_mean_over_built_hybrids(head, dtype, draws, monkeypatch):
    """Each head's compiled hybrids (never written out) against the hybrids written out and
    combined by the autograd path: single swaps of either pair and the joint swap, two members
    with their own donors or shared ones, a capsule head's last tile part full."""
    import ccwnet.model
    from ccwnet.mediation import _hybrid_mean

    calls = []
    for name in ("mean_over_hybrids", "route_hybrid_mean"):  # count the compiled path's calls
        kernel = getattr(ccwnet.model, name)
        monkeypatch.setattr(ccwnet.model, name, lambda *a, k=kernel: calls.append(1) or k(*a))
    torch.manual_seed(5)
    nets = [
        CCWNet(
            6,
            SPEC,
            head,
            concept_dim=4,
            hidden=(8,),
            capsules=3,
            generator=torch.Generator().manual_seed(s),
        ).to(dtype)
        for s in (1, 2)
    ]
    for net in nets:  # a bias that matters
        with torch.no_grad():
            for name, p in net.named_parameters():
                if name == "b":
                    p.normal_()
    weights = [dict(n.named_parameters()) for n in nets]
    joined = Stack(
        SPEC, nets[0].settings, {k: torch.stack([w[k] for w in weights]) for k in weights[0]}
    )
    B, N = 7, 11
    f = joined.features(nets[0].normalize(3.0 * torch.randn(2, B, 4, 4, dtype=dtype)))
    donor_f = joined.features(nets[0].normalize(3.0 * torch.randn(2, N, 4, 4, dtype=dtype)))
    idx = [torch.randint(N, (2, B, draws)) for _ in range(2)]
    tol = 1e-12 if dtype == torch.float64 else 2e-6
    for donors in ({0: idx[0]}, {1: idx[1]}, {0: idx[0], 1: idx[1]}, {1: idx[1][0]}):
        with torch.no_grad():
            got = _hybrid_mean(SPEC, joined.combine, f, donor_f, donors)
        assert len(calls) == 1  # the compiled path, never writing the hybrids out
        with torch.enable_grad():  # the written-out hybrids, through the torch path
            want = _hybrid_mean(SPEC, lambda x: joined.combine(x).detach(), f, donor_f, donors)
        assert len(calls) == 1
        calls.clear()
        assert got.shape == (2, B, 2) and got.dtype == dtype
        torch.testing.assert_close(got, want, rtol=tol, atol=tol)


def test_the_compiled_exp_and_tanh_are_within_an_ulp_or_two_of_libm():
    import numba
    import numpy as np

    from ccwnet import fastmath

    exp = numba.njit(lambda x: np.array([fastmath.exp_nonpositive(t) for t in x], dtype=np.float32))
    tanh = numba.njit(lambda x: np.array([fastmath.tanh(t) for t in x], dtype=np.float32))
    x = -np.linspace(0.0, 87.0, 200_001).astype(np.float32)
    ref = np.exp(x.astype(np.float64))
    assert np.max(np.abs(exp(x) - ref) / ref) < 1.5 * 2.0**-23
    assert exp(np.zeros(1, np.float32))[0] == 1.0
    assert np.isnan(exp(np.array([np.nan], np.float32))[0])
    exp64 = numba.njit(lambda x: np.array([fastmath.exp_nonpositive(t) for t in x]))
    x64 = -np.linspace(0.0, 708.0, 400_001)
    assert np.max(np.abs(exp64(x64) - np.exp(x64)) / np.exp(x64)) < 2.0 * 2.0**-52
    assert exp64(np.zeros(1))[0] == 1.0 and np.isnan(exp64(np.array([np.nan]))[0])
    t = np.linspace(-12.0, 12.0, 200_001).astype(np.float32)
    assert np.max(np.abs(tanh(t) - np.tanh(t.astype(np.float64)))) < 2.0**-22
    assert np.array_equal(np.sign(tanh(t)), np.sign(t))
