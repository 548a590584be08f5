"""The cohort trainer on a small synthetic task: it learns, aligns and checkpoints, and each
member of a cohort trains as it would alone."""

import math
import typing
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest
import torch

from ccwnet import Cohort, ConceptSpec, Dataset, TrainConfig, load_model
from ccwnet.explain import evaluate
from ccwnet.optim import clip_per_member

SPEC = ConceptSpec(pairs=(("Lead", "Lag"), ("Climb", "Dive")))


def _data(n, seed):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, 4, generator=g)
    t = torch.stack((x[:, 0] + 0.3 * torch.randn(n, generator=g) > 0, x[:, 1] > 0), dim=1)
    z = torch.tanh(torch.cat((x, x[:, :2] * x[:, 2:]), dim=1))
    y = torch.tanh(torch.stack((x[:, 0] - 0.5 * x[:, 1], 0.8 * x[:, 1] + 0.2 * x[:, 3]), 1))
    return Dataset(z, x, t, y)


def _one(cfg, train=None, val=None, **kw):
    return Cohort(SPEC, [cfg], train or _data(600, 0), val or _data(200, 1), **kw)


@pytest.mark.parametrize("head", ["cbm", "capsule", "attention"])
def test_a_run_learns_and_logs(head, tmp_path):
    cfg = TrainConfig(
        head=head,
        concept_dim=4,
        hidden=(16,),
        epochs=4,
        warmup_epochs=2,
        batch_size=128,
        learning_rate=3e-3,
        checkpoint_every=2,
    )
    run = _one(cfg, _data(1500, 0), _data(300, 1), checkpoint_dirs=[tmp_path])
    history = run.fit()[0]
    assert [r["epoch"] for r in history] == [0, 1, 2, 3]
    assert not history[1]["aligning"] and history[2]["aligning"]
    assert math.isnan(history[0]["train_align_loss"]) and history[3]["train_align_loss"] >= 0
    assert history[-1]["val_mse"] < history[0]["val_mse"]
    assert "val_alignment" not in history[1] and -1 <= history[3]["val_alignment"] <= 1
    assert history[3]["overlap_coverage"] > 0.5
    assert sorted(p.name for p in tmp_path.iterdir()) == ["epoch002.pt", "epoch004.pt"]
    saved = torch.load(tmp_path / "epoch004.pt", weights_only=True)
    assert saved["config"]["head"] == head and len(saved["history"]) == 4


def test_same_seed_same_run():
    cfg = TrainConfig(concept_dim=4, hidden=(8,), epochs=2, warmup_epochs=1, batch_size=256)
    runs = [_one(cfg).fit()[0] for _ in range(2)]
    assert runs[0][-1]["val_mse"] == runs[1][-1]["val_mse"]
    assert runs[0][-1]["val_alignment"] == runs[1][-1]["val_alignment"]


def test_config_checks_and_members_that_cannot_share_a_cohort():
    with pytest.raises(ValueError, match="warmup_epochs"):
        TrainConfig(epochs=3, warmup_epochs=3)
    with pytest.raises(ValueError, match="pool_size"):
        TrainConfig(samples=8, pool_size=4)
    with pytest.raises(ValueError, match="val_rows"):
        TrainConfig(val_rows=-1)
    base = TrainConfig(concept_dim=4, hidden=(8,), epochs=2, warmup_epochs=1)
    with pytest.raises(ValueError, match="learning_rate differs"):
        Cohort(SPEC, [base, replace(base, seed=1, learning_rate=0.1)], _data(100, 0), _data(50, 1))
    with pytest.raises(ValueError, match="at least one member"):
        Cohort(SPEC, [], _data(100, 0), _data(50, 1))


def test_the_reference_model_lags_and_gives_every_target():
    from ccwnet.mediation import indirect_from_features

    cfg = TrainConfig(
        concept_dim=4,
        hidden=(8,),
        epochs=3,
        warmup_epochs=1,
        batch_size=128,
        refresh_fraction=0.1,
        lambda_align=0.05,
        samples=8,
        pool_size=8,
    )
    run = _one(cfg)
    run.fit()
    moved = [(run.reference.w[k] - v).abs().max().item() for k, v in run.params.items()]
    assert max(moved) > 0  # it lags...
    # ...and the targets of the last epoch come from it: its features of both folds and its head.
    reference, folds = run.reference, run.donors.folds
    feats = [run._features(reference, run.train.z, rows) for rows in folds]
    for k, rows in enumerate(folds):
        want = indirect_from_features(
            SPEC,
            reference.combine,
            feats[1 - k],
            run.train.treatment[rows],
            feats[k],
            run.donors.train[k],
            cfg.samples,
        )
        torch.testing.assert_close(run.targets[:, rows], want)


@pytest.mark.parametrize("head", ["cbm", "capsule", "attention"])
def test_saved_model_loads_back(head, tmp_path):
    cfg = TrainConfig(head=head, concept_dim=4, hidden=(8,), epochs=2, warmup_epochs=1)
    run = _one(cfg, _data(300, 0), _data(100, 1))
    run.fit()
    run.save(0, tmp_path / "model.pt")
    model, loaded_cfg = load_model(tmp_path / "model.pt")
    assert loaded_cfg == cfg
    z = _data(50, 2).z
    with torch.no_grad():
        torch.testing.assert_close(model(z).y, run.model(0)(z).y, rtol=0, atol=0)


def test_the_trainer_leaves_torch_global_generator_alone():
    torch.manual_seed(123)
    before = torch.random.get_rng_state()
    _one(TrainConfig(concept_dim=4, hidden=(8,), epochs=2, warmup_epochs=1)).fit()
    assert torch.equal(torch.random.get_rng_state(), before)


def test_every_constructor_setting_round_trips_through_config_and_file(tmp_path):
    cfg = TrainConfig(
        head="capsule",
        concept_dim=3,
        hidden=(8, 6),
        capsules=3,
        routing_iters=2,
        epochs=2,
        warmup_epochs=1,
    )
    run = _one(cfg, _data(300, 0), _data(100, 1))
    assert run.params["W"].shape[2] == 3 and run.settings["hidden"] == (8, 6)
    run.fit()
    run.save(0, tmp_path / "model.pt")
    model, loaded = load_model(tmp_path / "model.pt")
    assert loaded == cfg and model.settings == run.model(0).settings
    torch.save({"state_dict": {}}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a CCW-Net model"):
        load_model(tmp_path / "other.pt")
    for seed in range(8):  # random bytes: named as no archive, whichever way torch would fail
        (tmp_path / "noise.pt").write_bytes(np.random.default_rng(seed).bytes(3000))
        with pytest.raises(ValueError, match="not a model file: its bytes are not a torch archive"):
            load_model(tmp_path / "noise.pt")
    whole = (tmp_path / "model.pt").read_bytes()
    (tmp_path / "cut.pt").write_bytes(whole[:1000])  # an archive cut short: damaged, not foreign
    with pytest.raises(ValueError, match="not a complete model file"):
        load_model(tmp_path / "cut.pt")


def _unlabelled(data: Dataset, every: int = 3) -> Dataset:
    """data with the second pair unlabelled on every `every`-th row."""
    labelled = torch.ones_like(data.treatment)
    labelled[::every, 1] = False
    return Dataset(data.z, data.x, data.treatment, data.y, labelled)


def test_an_unlabelled_pair_gives_no_concept_loss():
    data = _unlabelled(_data(60, 2))
    for head in ("cbm", "capsule"):
        cfg = TrainConfig(head=head, concept_dim=4, hidden=(8,), epochs=2, warmup_epochs=1)
        model = _one(cfg, _data(60, 0), _data(20, 1)).model(0)
        out = model(data.z)
        flipped = data.treatment.clone()
        flipped[::3, 1] = ~flipped[::3, 1]  # what an unlabelled pair says must not matter
        loss = model.concept_loss(out.s, out.c, data.treatment, data.labelled)
        assert loss.item() == pytest.approx(
            model.concept_loss(out.s, out.c, flipped, data.labelled).item()
        )
        assert loss.item() != pytest.approx(model.concept_loss(out.s, out.c, flipped).item())
        everyone = torch.ones_like(data.treatment)  # all labelled = the unmasked loss
        assert model.concept_loss(out.s, out.c, data.treatment, everyone).item() == pytest.approx(
            model.concept_loss(out.s, out.c, data.treatment).item()
        )


def test_rows_with_an_unlabelled_pair_are_no_donors_targets_or_scores():
    from ccwnet.explain import explain, final_references

    train, val = _unlabelled(_data(900, 0)), _unlabelled(_data(300, 1))
    cfg = TrainConfig(
        concept_dim=4, hidden=(8,), epochs=3, warmup_epochs=1, batch_size=256, lambda_align=0.05
    )
    run = Cohort(SPEC, [cfg], train, val)
    run.fit()
    incomplete = set(range(0, 900, 3))
    rows = torch.cat(run.donors.folds).tolist()
    assert sorted(rows) == [i for i in range(900) if i not in incomplete]  # donors and queries
    assert run.targets[:, ::3].abs().sum() == 0  # no alignment target
    model = run.model(0)
    refs = final_references(model, cfg, train)
    assert len(refs.reference.covariates) == 600
    ex = explain(model, val, cfg, refs, torch.Generator().manual_seed(0))
    assert not ex.active[::3].any() and ex.active[1::3].sum(dim=1).eq(2).all()
    metrics = evaluate(model, val, cfg)
    correct = (ex.scores[:, 1] > 0) == val.treatment[:, 1]
    assert metrics["acc_Climb_Dive"] == pytest.approx(
        correct[val.labelled[:, 1]].double().mean().item()
    )
    assert metrics["acc_all_Climb_Dive"] == pytest.approx(correct.double().mean().item())
    assert metrics["acc_Lead_Lag"] == metrics["acc_all_Lead_Lag"]


def test_clipping_scales_each_member_by_its_own_norm():
    # Member 0's gradient has norm 10 (clipped to 5), member 1's norm 1 (left alone).
    a = torch.tensor([[6.0, 0.0], [0.6, 0.0]])
    b = torch.tensor([[[8.0]], [[0.8]]])
    norms = clip_per_member([a, b], max_norm=5.0)
    torch.testing.assert_close(norms, torch.tensor([10.0, 1.0]))
    torch.testing.assert_close(a, torch.tensor([[3.0, 0.0], [0.6, 0.0]]), rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(b, torch.tensor([[[4.0]], [[0.8]]]), rtol=1e-6, atol=1e-6)
    # The same as torch's own clipping of each member's gradients alone.
    g = torch.Generator().manual_seed(0)
    grads = [torch.randn(3, 4, 5, generator=g) * 3, torch.randn(3, 7, generator=g)]
    alone = [[p[m].clone() for p in grads] for m in range(3)]
    clip_per_member(grads, 2.0)
    for m, own in enumerate(alone):
        params = [torch.nn.Parameter(torch.zeros_like(p)) for p in own]
        for p, gr in zip(params, own, strict=True):
            p.grad = gr
        torch.nn.utils.clip_grad_norm_(params, 2.0)
        for p, got in zip(params, grads, strict=True):
            torch.testing.assert_close(got[m], p.grad)


def test_clipping_bounds_each_step():
    cfg = TrainConfig(
        concept_dim=4, hidden=(8,), epochs=2, warmup_epochs=1, batch_size=600, learning_rate=0.1
    )
    moved = {}
    for clip in (0.0, 1e-9):
        run = _one(replace(cfg, grad_clip=clip))
        start = {k: v.detach().clone() for k, v in run.params.items()}
        run._epoch(aligning=False)  # one step: the whole split is one batch
        moved[clip] = max((v - start[k]).abs().max().item() for k, v in run.params.items())
    # Adam's first step moves every weight by ~lr whatever the gradient's size, unless the
    # clipped gradient is so small that eps dominates it.
    assert moved[0.0] == pytest.approx(0.1, rel=1e-3) and moved[1e-9] < 0.01
    with pytest.raises(ValueError, match="grad_clip"):
        TrainConfig(grad_clip=-1.0)


def _drop_seconds(history):
    frame = pd.DataFrame(history)
    return frame.drop(columns=[c for c in frame if c.startswith("seconds")])


def test_one_warm_up_forked_into_both_regimes_equals_two_runs_from_scratch():
    train, val = _data(600, 0), _data(200, 1)
    base = TrainConfig(concept_dim=4, hidden=(8,), epochs=4, warmup_epochs=2, batch_size=128)
    warm = _one(base, train, val)
    warm.fit(until=base.warmup_epochs)
    configs = [replace(base, lambda_align=lam) for lam in (0.0, 0.05)]
    forked = warm.fork(configs, [0, 0])
    forked.fit()
    for m, cfg in enumerate(configs):
        scratch = _one(cfg, train, val)
        scratch.fit()
        for k, v in scratch.params.items():
            torch.testing.assert_close(forked.params[k][m], v[0], rtol=1e-5, atol=1e-6)
        a, b = _drop_seconds(scratch.histories[0]), _drop_seconds(forked.histories[m])
        # atol: phi_mu is a small residual share (~0.01), whose float32 rounding is absolute.
        pd.testing.assert_frame_equal(a, b, rtol=1e-4, atol=1e-6)
    with pytest.raises(ValueError, match="alignment has started"):
        forked.fork(configs, [0, 1])


def test_a_seeds_baseline_and_causal_members_read_the_same_minibatches():
    base = TrainConfig(concept_dim=4, hidden=(8,), epochs=3, warmup_epochs=1, batch_size=128)
    run = Cohort(
        SPEC, [replace(base, lambda_align=lam) for lam in (0.0, 0.05)], _data(600, 0), _data(200, 1)
    )
    assert run.stream_of == [0, 0] and len(run.streams) == 1
    other = Cohort(SPEC, [base, replace(base, seed=1)], _data(600, 0), _data(200, 1))
    assert other.stream_of == [0, 1]


@pytest.mark.parametrize("head", ["cbm", "capsule", "attention"])
def test_a_member_trains_as_it_would_alone_whoever_shares_its_cohort(head):
    """Four members (two seeds x two regimes, forked from one warm-up) against each trained
    alone from scratch, 300 steps of warm-up and alignment, in float64 (in float32 Adam turns
    the last-bit differences of batched products on near-zero gradients into whole steps);
    and member (seed 0, causal) with another partner."""
    double = lambda d: Dataset(d.z.double(), d.x.double(), d.treatment, d.y.double())  # noqa: E731
    train, val = double(_data(960, 0)), double(_data(200, 1))
    base = TrainConfig(
        head=head,
        concept_dim=4,
        hidden=(12,),
        epochs=10,
        warmup_epochs=4,
        batch_size=32,
        learning_rate=3e-3,
        grad_clip=1.0,
        samples=8,
        pool_size=16,
        logit_scale=10.0 if head == "attention" else 1.0,
    )
    seeds = (0, 1)
    warm = Cohort(SPEC, [replace(base, seed=s, lambda_align=0.0) for s in seeds], train, val)
    warm.fit(until=base.warmup_epochs)
    configs = [replace(base, seed=s, lambda_align=lam) for lam in (0.0, 0.1) for s in seeds]
    cohort = warm.fork(configs, [seeds.index(c.seed) for c in configs])
    cohort.fit()
    for m, cfg in enumerate(configs):
        alone = _one(cfg, train, val)
        alone.fit()
        for k, v in alone.params.items():
            torch.testing.assert_close(cohort.params[k][m], v[0], rtol=1e-9, atol=1e-11)
        ours, theirs = cohort.histories[m][-1], alone.histories[0][-1]
        for key in (
            "val_mse",
            "val_alignment",
            "train_align_loss" if cfg.lambda_align else "train_mse",
        ):
            assert ours[key] == pytest.approx(theirs[key], rel=1e-9, abs=1e-12), key
        assert cohort.selected_epochs[m] == alone.selected_epochs[0]
    partner = Cohort(SPEC, [configs[2], replace(configs[2], seed=7)], train, val)
    partner.fit()
    for k, v in partner.params.items():
        torch.testing.assert_close(v[0], cohort.params[k][2], rtol=1e-9, atol=1e-11)


def test_validation_alignment_on_a_subset_and_fit_metrics_on_every_row():
    train, val = _data(600, 0), _data(200, 1)
    cfg = TrainConfig(concept_dim=4, hidden=(8,), epochs=2, warmup_epochs=1, batch_size=128)
    whole, some = _one(cfg, train, val), _one(replace(cfg, val_rows=50), train, val)
    whole.fit(), some.fit()
    assert len(some.val_subset) == 50 and len(whole.val_subset) == 200
    assert some.histories[0][-1]["val_mse"] == pytest.approx(
        evaluate(some.model(0), val, cfg)["mse"]
    )
    assert some.histories[0][-1]["val_alignment"] != whole.histories[0][-1]["val_alignment"]
    two = Cohort(SPEC, [replace(cfg, val_rows=50), replace(cfg, val_rows=50, seed=3)], train, val)
    two.fit()
    assert torch.equal(two.val_subset, some.val_subset)  # whatever the members' seeds


class _HandSetObjective(Cohort):
    """A cohort whose validation objective is set by hand, epoch by epoch, member by member."""

    objectives: typing.ClassVar[dict[int, list[float]]] = {}

    def _validate(self, *args):
        rows = super()._validate(*args)
        for m, row in enumerate(rows):
            if self.epochs_done < len(self.objectives[m]):  # not the kept epoch's late estimate
                row["val_objective"] = self.objectives[m][self.epochs_done]
        return rows


def _weights_equal(model, state) -> bool:
    return all(torch.equal(v, state[k]) for k, v in model.state_dict().items())


def test_keep_best_ends_each_member_on_its_own_best_aligning_epoch(tmp_path):
    cfg = TrainConfig(
        concept_dim=4,
        hidden=(8,),
        epochs=6,
        warmup_epochs=2,
        batch_size=128,
        checkpoint_every=1,
        keep="best",
    )
    _HandSetObjective.objectives = {
        0: [0.0, 0.0, 5.0, 1.0, 3.0, 2.0],  # best aligning: 3
        1: [9.0, 9.0, 0.5, 4.0, 3.0, 2.0],
    }  # best aligning: 2
    dirs = [tmp_path / "a", tmp_path / "b"]
    run = _HandSetObjective(
        SPEC,
        [cfg, replace(cfg, seed=1, lambda_align=0.1)],
        _data(600, 0),
        _data(200, 1),
        checkpoint_dirs=dirs,
    )
    run.fit()
    assert run.selected_epochs == [3, 2]  # the warm-up's lower objectives are never selected
    for m, (epoch, folder) in enumerate(zip((3, 2), dirs, strict=True)):
        kept = torch.load(folder / f"epoch{epoch + 1:03d}.pt", weights_only=True)["state_dict"]
        assert _weights_equal(run.model(m), kept)
        last = torch.load(folder / f"epoch{cfg.epochs:03d}.pt", weights_only=True)["state_dict"]
        assert not _weights_equal(run.model(m), last)
    val = _data(200, 1)
    assert evaluate(run.model(0), val, cfg)["mse"] == pytest.approx(run.histories[0][3]["val_mse"])


def test_a_baseline_estimates_its_alignment_every_few_epochs_and_on_its_kept_one():
    """Skipping a baseline's estimates changes no member's training, and its kept epoch (3,
    set by hand, between estimates) is estimated once training is done."""
    cfg = TrainConfig(
        concept_dim=4,
        hidden=(8,),
        epochs=7,
        warmup_epochs=2,
        batch_size=128,
        keep="best",
        samples=8,
        pool_size=8,
    )  # every pooled donor drawn: no Monte Carlo choice
    _HandSetObjective.objectives = {
        0: [0.0, 0.0, 5.0, 1.0, 3.0, 2.0, 4.0],
        1: [0.0, 0.0, 5.0, 4.0, 3.0, 2.0, 1.0],
    }
    runs = []
    for every in (1, 3):
        configs = [
            replace(cfg, baseline_alignment_every=every, lambda_align=lam) for lam in (0.0, 0.1)
        ]
        run = _HandSetObjective(SPEC, configs, _data(600, 0), _data(200, 1))
        run.fit()
        runs.append(run)
    every_epoch, sparse = runs
    assert sparse.selected_epochs == every_epoch.selected_epochs == [3, 6]
    estimated = [r["epoch"] for r in sparse.histories[0] if "val_alignment" in r]
    assert estimated == [3, 4, 6]  # kept; (4 + 1 - 2) % 3 == 0; last
    assert -1.0 <= sparse.histories[0][3]["val_alignment"] <= 1.0
    # Estimated after training through the kept (epoch 3) weights: what estimating it then gave.
    late, then = (
        sparse.histories[0][3]["val_alignment"],
        every_epoch.histories[0][3]["val_alignment"],
    )
    assert late == pytest.approx(then, abs=1e-5)
    assert (
        abs(late - every_epoch.histories[0][6]["val_alignment"]) > 1e-4
    )  # the last weights would differ
    assert all("val_alignment" in r for r in sparse.histories[1] if r["aligning"])
    for k, v in sparse.params.items():
        assert torch.equal(v, every_epoch.params[k])
    # The causal member's estimates go through one member's passes here and two there: float32 rounding.
    pd.testing.assert_frame_equal(
        _drop_seconds(sparse.histories[1]),
        _drop_seconds(every_epoch.histories[1]),
        rtol=1e-4,
        atol=1e-6,
    )
    assert [r["val_mse"] for r in sparse.histories[0]] == [
        r["val_mse"] for r in every_epoch.histories[0]
    ]
    with pytest.raises(ValueError, match="baseline_alignment_every"):
        TrainConfig(baseline_alignment_every=0)


def test_keep_last_and_the_objective_of_each_regime():
    base = TrainConfig(concept_dim=4, hidden=(8,), epochs=3, warmup_epochs=1, batch_size=128)
    run = Cohort(
        SPEC, [replace(base, lambda_align=lam) for lam in (0.0, 0.5)], _data(600, 0), _data(200, 1)
    )
    histories = run.fit()
    assert run.selected_epochs == [2, 2]
    for lam, history in zip((0.0, 0.5), histories, strict=True):
        for row in history:
            align = lam * row["val_align_loss"] if row["aligning"] else 0.0
            assert row["val_objective"] == pytest.approx(row["val_mse"] + align)
            assert row["val_concept_loss"] > 0
        assert history[-1]["val_align_loss"] > 0  # measured for the baseline too, never weighed
    with pytest.raises(ValueError, match=r"TrainConfig\.keep"):
        TrainConfig(keep="first")


@pytest.mark.slow  # ~1 min of compiling
def test_the_compiled_step_trains_as_the_eager_one():
    """TrainConfig.compile: the capsule head (the most operations) warmed up and forked into
    both regimes, one seed each, with an epoch's last batch short (run eagerly), in float64:
    the same weights, history and selected epochs as the eager step's, to rounding."""
    double = lambda d: Dataset(d.z.double(), d.x.double(), d.treatment, d.y.double())  # noqa: E731
    train, val = double(_data(300, 0)), double(_data(100, 1))
    base = TrainConfig(
        head="capsule",
        concept_dim=4,
        hidden=(12,),
        epochs=5,
        warmup_epochs=2,
        batch_size=64,
        learning_rate=3e-3,
        grad_clip=1.0,
        samples=8,
        pool_size=16,
        keep="best",
    )
    # One warm-up (eager) forked twice: the compiled graph of the aligning step, which holds
    # both a baseline and a causal group, against the eager step from the same state.
    warm = Cohort(SPEC, [replace(base, lambda_align=0.0)], train, val)
    warm.fit(until=base.warmup_epochs)
    runs = []
    for compiled in (False, True):
        cfg = replace(base, compile=compiled)
        cohort = warm.fork([replace(cfg, lambda_align=lam) for lam in (0.0, 0.1)], [0, 0])
        cohort.fit()
        runs.append(cohort)
        assert bool(cohort._compiled) == compiled
    eager, compiled = runs
    for k, v in eager.params.items():
        torch.testing.assert_close(compiled.params[k], v, rtol=1e-9, atol=1e-11)
    for ours, theirs in zip(compiled.histories, eager.histories, strict=True):
        for key in ("train_mse", "val_mse", "val_alignment"):
            assert ours[-1][key] == pytest.approx(theirs[-1][key], rel=1e-9, abs=1e-12), key
    assert compiled.selected_epochs == eager.selected_epochs
    assert math.isnan(compiled.histories[0][-1]["train_align_loss"])
    assert compiled.histories[1][-1]["train_align_loss"] > 0


@pytest.mark.parametrize("head", ["cbm", "capsule"])
def test_validation_alignment_is_the_held_out_estimate_through_the_members_own_weights(head):
    """After an aligning epoch the reference model lags the member; the validation estimate is
    explain's, with fold 0's rows (concept vectors from the member) as references and the
    member's own decoder: what the held-out alignment measures, not the lag's."""
    from ccwnet.explain import explain
    from ccwnet.references import References, ReferenceSet

    train, val = _data(600, 0), _data(200, 1)
    cfg = TrainConfig(
        head=head,
        concept_dim=4,
        hidden=(8,),
        epochs=3,
        warmup_epochs=1,
        batch_size=128,
        samples=8,
        pool_size=8,
    )  # every pooled donor drawn: no Monte Carlo choice
    run = _one(cfg, train, val)
    run.fit()
    row = run._validate(aligning=True)[0]
    model, fold0 = run.model(0), run.donors.folds[0]
    mediators = model(train.z[fold0]).c.detach()
    own = References(
        ReferenceSet.build(train.x[fold0], train.treatment[fold0], mediators, cfg.caliper, cfg.tau),
        model.frozen_decoder(),
    )
    ex = explain(model, val, cfg, own, pool=run.donors.val)
    assert row["val_alignment"] == pytest.approx(float(ex.cos[ex.active].mean()), abs=1e-5)
    through_reference = References(own.reference, run.reference.select(slice(0, 1)))
    lag = explain(model, val, cfg, through_reference, pool=run.donors.val)
    assert abs(float(lag.cos[lag.active].mean()) - row["val_alignment"]) > 1e-3  # the lag shows


@pytest.mark.parametrize("written_out", [False, True])
def test_the_cohorts_adam_is_torch_optim_adams(written_out):
    """ccwnet.optim.Adam (its step, torch.optim.adam.adam, bit for bit; or the compiled step's
    written-out update, step size and bias correction as 0-d tensors, to rounding) against
    torch.optim.Adam on the same gradients for 20 steps, float64, the second half from one
    member's moments alone (a fork): an error in the bias corrections or the selection would
    pass the compiled-versus-eager and cohort-versus-alone tests, which share them."""
    from ccwnet import optim

    g = torch.Generator().manual_seed(0)
    start = {
        "a": torch.randn(3, 4, 5, generator=g, dtype=torch.float64),
        "b": torch.randn(3, 7, generator=g, dtype=torch.float64),
    }
    ours = {k: v.clone() for k, v in start.items()}
    theirs = [torch.nn.Parameter(v.clone()) for v in start.values()]
    reference = torch.optim.Adam(theirs, lr=0.01)
    mine = optim.Adam(ours, 0.01)
    for step in range(20):
        if step == 10:  # the second half from member 1's moments alone, in fresh optimizers
            one = torch.tensor([1])
            ours = {k: v[one].clone() for k, v in ours.items()}
            mine = mine.select(one)
            states = [reference.state[p] for p in theirs]
            theirs = [torch.nn.Parameter(p.detach()[one].clone()) for p in theirs]
            reference = torch.optim.Adam(theirs, lr=0.01)
            for p, st in zip(theirs, states, strict=True):
                reference.state[p] = {
                    "step": st["step"].clone(),
                    "exp_avg": st["exp_avg"][one].clone(),
                    "exp_avg_sq": st["exp_avg_sq"][one].clone(),
                }
        grads = {
            k: torch.randn(v.shape, generator=g, dtype=torch.float64) * 0.1 for k, v in ours.items()
        }
        for p, gr in zip(theirs, grads.values(), strict=True):
            p.grad = gr.clone()
        reference.step()
        if written_out:
            step_size, bias2_sqrt = map(start["a"].new_tensor, mine.count_step())
            with torch.no_grad():
                optim.adam_update_(
                    list(ours.values()),
                    list(grads.values()),
                    (mine.exp_avg, mine.exp_avg_sq),
                    step_size,
                    bias2_sqrt,
                )
        else:
            mine.step(ours.values(), grads.values())
    assert all(float(s) == 20 for s in mine.steps)
    for got, want in zip(ours.values(), theirs, strict=True):
        if written_out:
            torch.testing.assert_close(got, want.detach(), rtol=1e-12, atol=1e-14)
        else:
            assert torch.equal(got, want.detach())
