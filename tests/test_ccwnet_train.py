"""The CCW-Net trainer on a small synthetic task: it learns, aligns and checkpoints."""

import math
from dataclasses import replace

import pandas as pd
import pytest
import torch

from ccwnet import ConceptSpec
from ccwnet.train import Dataset, TrainConfig, Trainer, evaluate

SPEC = ConceptSpec(pairs=(("Lead", "Lag"), ("Climb", "Dive")))


def _data(n, seed):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, 4, generator=g)
    t = torch.stack((x[:, 0] + 0.3 * torch.randn(n, generator=g) > 0, x[:, 1] > 0), dim=1)
    z = torch.tanh(torch.cat((x, x[:, :2] * x[:, 2:]), dim=1))
    y = torch.tanh(torch.stack((x[:, 0] - 0.5 * x[:, 1], 0.8 * x[:, 1] + 0.2 * x[:, 3]), 1))
    return Dataset(z, x, t, y)


@pytest.mark.parametrize("head", ["cbm", "capsule", "attention"])
def test_trainer_learns_and_logs(head, tmp_path):
    cfg = TrainConfig(head=head, concept_dim=4, hidden=(16,), epochs=4, warmup_epochs=2,
                      batch_size=128, learning_rate=3e-3, checkpoint_every=2)  # fmt: skip
    trainer = Trainer(SPEC, cfg, _data(1500, 0), _data(300, 1), checkpoint_dir=tmp_path)
    history = trainer.fit()
    assert [r["epoch"] for r in history] == [0, 1, 2, 3]
    assert not history[1]["aligning"] and history[2]["aligning"]
    assert math.isnan(history[0]["train_align_loss"]) and history[3]["train_align_loss"] >= 0
    assert history[-1]["val_mse"] < history[0]["val_mse"]
    assert "val_alignment" not in history[1] and -1 <= history[3]["val_alignment"] <= 1
    assert history[3]["overlap_coverage"] > 0.5
    assert sorted(p.name for p in tmp_path.iterdir()) == ["epoch002.pt", "epoch004.pt"]
    saved = torch.load(tmp_path / "epoch004.pt", weights_only=False)
    assert saved["config"]["head"] == head and len(saved["history"]) == 4


def test_same_seed_same_run():
    cfg = TrainConfig(concept_dim=4, hidden=(8,), epochs=2, warmup_epochs=1, batch_size=256)
    runs = [Trainer(SPEC, cfg, _data(600, 0), _data(200, 1)).fit() for _ in range(2)]
    assert runs[0][-1]["val_mse"] == runs[1][-1]["val_mse"]
    assert runs[0][-1]["val_alignment"] == runs[1][-1]["val_alignment"]


def test_row_refresh_mode_and_config_checks():
    cfg = TrainConfig(concept_dim=4, hidden=(8,), epochs=3, warmup_epochs=1, batch_size=256,
                      reference_model="rows", refresh_fraction=0.5)  # fmt: skip
    trainer = Trainer(SPEC, cfg, _data(600, 0), _data(200, 1))
    trainer.fit()
    first = trainer.folds[0].reference.mediators
    assert first.shape == (300, 4, 4)
    with pytest.raises(ValueError, match="reference_model"):
        TrainConfig(reference_model="nope")
    with pytest.raises(ValueError, match="warmup_epochs"):
        TrainConfig(epochs=3, warmup_epochs=3)
    with pytest.raises(ValueError, match="pool_size"):
        TrainConfig(samples=8, pool_size=4)


def test_polyak_reference_model_lags_the_model():
    cfg = TrainConfig(concept_dim=4, hidden=(8,), epochs=3, warmup_epochs=1, batch_size=128,
                      refresh_fraction=0.1)  # fmt: skip
    trainer = Trainer(SPEC, cfg, _data(600, 0), _data(200, 1))
    trainer.fit()
    lagged = dict(trainer.lagged.named_parameters())
    moved = [(lagged[n] - p).abs().max().item() for n, p in trainer.model.named_parameters()]
    assert max(moved) > 0  # it lags...
    # ...and every target comes from it: the decoder and each reference row's concept vectors.
    for fold in trainer.folds:
        assert fold.decoder.__self__ is trainer.lagged
        with torch.no_grad():
            expected = trainer.lagged(trainer.train.z[fold.rows]).c
        torch.testing.assert_close(fold.reference.mediators, expected)


@pytest.mark.parametrize("head", ["cbm", "capsule", "attention"])
def test_saved_model_loads_back(head, tmp_path):
    from ccwnet.train import load_model

    cfg = TrainConfig(head=head, concept_dim=4, hidden=(8,), epochs=2, warmup_epochs=1)
    trainer = Trainer(SPEC, cfg, _data(300, 0), _data(100, 1))
    trainer.fit()
    trainer.save(tmp_path / "model.pt")
    model, loaded_cfg = load_model(tmp_path / "model.pt")
    assert loaded_cfg == cfg
    z = _data(50, 2).z
    with torch.no_grad():
        torch.testing.assert_close(model(z).y, trainer.model.eval()(z).y, rtol=0, atol=0)


def test_trainer_leaves_torch_global_generator_alone():
    torch.manual_seed(123)
    before = torch.random.get_rng_state()
    cfg = TrainConfig(concept_dim=4, hidden=(8,), epochs=2, warmup_epochs=1)
    Trainer(SPEC, cfg, _data(300, 0), _data(100, 1)).fit()
    assert torch.equal(torch.random.get_rng_state(), before)


def test_every_constructor_setting_round_trips_through_config_and_file(tmp_path):
    from ccwnet.train import load_model

    cfg = TrainConfig(head="capsule", concept_dim=3, hidden=(8, 6), capsules=3, routing_iters=2,
                      epochs=2, warmup_epochs=1)  # fmt: skip
    trainer = Trainer(SPEC, cfg, _data(300, 0), _data(100, 1))
    assert (trainer.model.capsules, trainer.model.routing_iters) == (3, 2)
    assert trainer.model.W.shape[1] == 3 and trainer.model.hidden == (8, 6)
    trainer.fit()
    trainer.save(tmp_path / "model.pt")
    model, loaded = load_model(tmp_path / "model.pt")
    assert loaded == cfg and model.settings == trainer.model.settings
    z = _data(40, 2).z
    with torch.no_grad():
        torch.testing.assert_close(model(z).y, trainer.model.eval()(z).y, rtol=0, atol=0)
    torch.save({"state_dict": {}}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a CCW-Net model"):
        load_model(tmp_path / "other.pt")


def _unlabelled(data: Dataset, every: int = 3) -> Dataset:
    """data with the second pair unlabelled on every `every`-th row."""
    labelled = torch.ones_like(data.treatment)
    labelled[::every, 1] = False
    return Dataset(data.z, data.x, data.treatment, data.y, labelled)


def test_an_unlabelled_pair_gives_no_concept_loss():
    data = _unlabelled(_data(60, 2))
    for head in ("cbm", "capsule"):
        cfg = TrainConfig(head=head, concept_dim=4, hidden=(8,), epochs=2, warmup_epochs=1)
        model = Trainer(SPEC, cfg, _data(60, 0), _data(20, 1)).model
        out = model(data.z)
        flipped = data.treatment.clone()
        flipped[::3, 1] = ~flipped[::3, 1]  # what an unlabelled pair says must not matter
        loss = model.concept_loss(out.s, out.c, data.treatment, data.labelled)
        assert loss.item() == pytest.approx(
            model.concept_loss(out.s, out.c, flipped, data.labelled).item())
        assert loss.item() != pytest.approx(model.concept_loss(out.s, out.c, flipped).item())
        everyone = torch.ones_like(data.treatment)  # all labelled = the unmasked loss
        assert model.concept_loss(out.s, out.c, data.treatment, everyone).item() == pytest.approx(
            model.concept_loss(out.s, out.c, data.treatment).item())


def test_rows_with_an_unlabelled_pair_are_no_donors_targets_or_scores():
    from ccwnet import evaluate, explain, final_references

    train, val = _unlabelled(_data(900, 0)), _unlabelled(_data(300, 1))
    cfg = TrainConfig(concept_dim=4, hidden=(8,), epochs=3, warmup_epochs=1, batch_size=256)
    trainer = Trainer(SPEC, cfg, train, val)
    trainer.fit()
    incomplete = set(range(0, 900, 3))
    rows = torch.cat([f.rows for f in trainer.folds]).tolist()
    assert sorted(rows) == [i for i in range(900) if i not in incomplete]  # donors and queries
    assert trainer.targets[::3].abs().sum() == 0  # no alignment target
    refs = final_references(trainer.model, cfg, train)
    assert len(refs.reference.covariates) == 600
    ex = explain(trainer.model, val, cfg, refs, torch.Generator().manual_seed(0))
    assert not ex.active[::3].any() and ex.active[1::3].sum(dim=1).eq(2).all()
    metrics = evaluate(trainer.model, val, cfg)
    correct = (ex.scores[:, 1] > 0) == val.treatment[:, 1]
    assert metrics["acc_Climb_Dive"] == pytest.approx(correct[val.labelled[:, 1]].double().mean().item())
    assert metrics["acc_all_Climb_Dive"] == pytest.approx(correct.double().mean().item())
    assert metrics["acc_Lead_Lag"] == metrics["acc_all_Lead_Lag"]


def test_gradient_clipping_bounds_each_step():
    cfg = TrainConfig(concept_dim=4, hidden=(8,), epochs=2, warmup_epochs=1, batch_size=600,
                      learning_rate=0.1)  # fmt: skip
    moved = {}
    for clip in (0.0, 1e-9):
        trainer = Trainer(SPEC, replace(cfg, grad_clip=clip), _data(600, 0), _data(200, 1))
        start = [p.detach().clone() for p in trainer.model.parameters()]
        trainer._epoch(aligning=False)  # one step: the whole split is one batch
        moved[clip] = max((p - q).abs().max().item() for p, q in zip(trainer.model.parameters(), start,
                                                                    strict=True))  # fmt: skip
    # Adam's first step moves every weight by ~lr whatever the gradient's size, unless the
    # clipped gradient is so small that eps dominates it.
    assert moved[0.0] == pytest.approx(0.1, rel=1e-3) and moved[1e-9] < 0.01
    with pytest.raises(ValueError, match="grad_clip"):
        TrainConfig(grad_clip=-1.0)


def test_one_warm_up_forked_into_both_regimes_equals_two_runs_from_scratch():
    train, val = _data(600, 0), _data(200, 1)
    base = TrainConfig(concept_dim=4, hidden=(8,), epochs=4, warmup_epochs=2, batch_size=128)
    warm = Trainer(SPEC, replace(base, lambda_align=0.0), train, val)
    warm.fit(until=base.warmup_epochs)
    state = warm.warm_state()
    for lam in (0.0, 0.05):
        cfg = replace(base, lambda_align=lam)
        scratch, forked = Trainer(SPEC, cfg, train, val), Trainer(SPEC, cfg, train, val)
        scratch.fit()
        forked.restore(state)
        forked.fit()
        for a, b in zip(scratch.model.parameters(), forked.model.parameters(), strict=True):
            assert torch.equal(a, b)
        drop = lambda h: pd.DataFrame(h).drop(columns="seconds")  # noqa: E731
        pd.testing.assert_frame_equal(drop(scratch.history), drop(forked.history), check_exact=True)
    with pytest.raises(ValueError, match="alignment has started"):
        forked.warm_state()


def test_a_partial_target_refresh_keeps_the_other_rows_targets():
    train, val = _data(600, 0), _data(200, 1)
    cfg = TrainConfig(concept_dim=4, hidden=(8,), epochs=3, warmup_epochs=1, batch_size=128,
                      target_refresh=0.25)  # fmt: skip
    trainer = Trainer(SPEC, cfg, train, val)
    trainer.fit(until=2)
    first = trainer.targets.clone()
    trainer.fit()
    changed = (trainer.targets != first).flatten(1).any(dim=1)
    assert changed.sum().item() == 2 * round(0.25 * 300)  # a quarter of each fold's rows
    with pytest.raises(ValueError, match="target_refresh"):
        TrainConfig(target_refresh=0.0)
    with pytest.raises(ValueError, match="val_rows"):
        TrainConfig(val_rows=-1)


def test_validation_alignment_on_a_subset_and_fit_metrics_on_every_row():
    from ccwnet import evaluate

    train, val = _data(600, 0), _data(200, 1)
    cfg = TrainConfig(concept_dim=4, hidden=(8,), epochs=2, warmup_epochs=1, batch_size=128)
    whole, some = Trainer(SPEC, cfg, train, val), Trainer(SPEC, replace(cfg, val_rows=50), train, val)
    whole.fit(), some.fit()
    assert len(some.val_subset) == 50 and len(whole.val_subset) == 200
    assert some.history[-1]["val_mse"] == evaluate(some.model, val, cfg)["mse"]
    assert some.history[-1]["val_alignment"] != whole.history[-1]["val_alignment"]


def _weights_equal(model, state) -> bool:
    return all(torch.equal(v, state[k]) for k, v in model.state_dict().items())


def test_keep_best_ends_on_the_aligning_epoch_of_lowest_validation_objective(tmp_path):
    cfg = TrainConfig(concept_dim=4, hidden=(16,), epochs=6, warmup_epochs=1, batch_size=64,
                      learning_rate=0.1, checkpoint_every=1, keep="best", seed=1)  # fmt: skip
    val = _data(300, 1)
    trainer = Trainer(SPEC, cfg, _data(900, 0), val, checkpoint_dir=tmp_path)
    history = trainer.fit()
    objective = [r["val_objective"] if r["aligning"] else math.inf for r in history]
    best = min(range(len(history)), key=objective.__getitem__)
    assert best != len(history) - 1  # this seed and step size: the last epoch is not the best
    assert trainer.selected_epoch == best
    kept = torch.load(tmp_path / f"epoch{best + 1:03d}.pt", weights_only=True)["state_dict"]
    assert _weights_equal(trainer.model, kept)
    last = torch.load(tmp_path / f"epoch{cfg.epochs:03d}.pt", weights_only=True)["state_dict"]
    assert not _weights_equal(trainer.model, last)
    assert evaluate(trainer.model, val, cfg)["mse"] == pytest.approx(history[best]["val_mse"])


def test_keep_last_and_the_objective_of_each_regime():
    base = TrainConfig(concept_dim=4, hidden=(8,), epochs=3, warmup_epochs=1, batch_size=128)
    runs = {lam: Trainer(SPEC, replace(base, lambda_align=lam), _data(600, 0), _data(200, 1))
            for lam in (0.0, 0.5)}  # fmt: skip
    for lam, trainer in runs.items():
        history = trainer.fit()
        assert trainer.selected_epoch == 2
        for row in history:
            align = lam * row["val_align_loss"] if row["aligning"] else 0.0
            assert row["val_objective"] == pytest.approx(row["val_mse"] + align)
            assert row["val_concept_loss"] > 0
        assert history[-1]["val_align_loss"] > 0  # measured for the baseline too, never weighed
    with pytest.raises(ValueError, match=r"TrainConfig\.keep"):
        TrainConfig(keep="first")
