"""Profiles: frozen, named, serialisable, and seeds kept apart."""

import dataclasses
import json

import pytest

from pipeline.config import PROFILES, CCWNetConfig, get_profile, to_json


def test_profiles_are_named_frozen_and_json():
    assert set(PROFILES) == {"smoke", "default", "paper"}
    for name, profile in PROFILES.items():
        assert profile.name == name
        with pytest.raises(dataclasses.FrozenInstanceError):
            profile.name = "x"  # type: ignore[misc]
        data = json.loads(to_json(profile))
        assert data["expert"]["latent_dim"] == profile.expert.latent_dim
        assert data["env"]["cone"]["min_aspect_deg"] == 30.0
    assert get_profile("paper").rollouts.samples == 500_000


def test_unknown_profile_lists_known_names():
    with pytest.raises(ValueError, match="known: smoke, default, paper"):
        get_profile("nope")


def test_training_seeds_stay_below_the_held_out_range():
    for p in PROFILES.values():
        e = p.expert
        assert e.seed + e.bc_episodes + e.dagger_rounds * e.dagger_episodes < e.validation_seed
        assert e.validation_seed + e.eval_episodes < e.held_out_seed
        assert p.rollouts.seed < e.validation_seed


def test_every_table_column_is_documented_in_data_readme():
    import re
    from pathlib import Path

    from pipeline.label_tables import BALANCE_SCHEMA, LABEL_SCHEMA
    from pipeline.run_tables import (
        CLOSED_LOOP_SCHEMA,
        FLIGHTS_SCHEMA,
        INTERVENTIONS_SCHEMA,
        METRICS_SCHEMA,
        RUNS_SCHEMA,
        SUMMARY_SCHEMA,
        WHATIF_SCHEMA,
        history_schema,
    )
    from pipeline.tables import EVAL_SCHEMA, TIMING_SCHEMA, TRAINING_SCHEMA, rollout_schema

    text = Path(__file__).parents[1].joinpath("data", "README.md").read_text()
    documented = set(re.findall(r"`([A-Za-z0-9_<>]+)`", text))
    # A documented `x_<name>` stands for x_ followed by one name.
    patterns = [re.compile(re.sub(r"<[a-z]+>", "[A-Za-z0-9_]+", d)) for d in documented if "<" in d]
    schemas = (TRAINING_SCHEMA, EVAL_SCHEMA, rollout_schema(2), LABEL_SCHEMA, BALANCE_SCHEMA,
               RUNS_SCHEMA, history_schema(), METRICS_SCHEMA, CLOSED_LOOP_SCHEMA, FLIGHTS_SCHEMA,
               SUMMARY_SCHEMA, TIMING_SCHEMA, INTERVENTIONS_SCHEMA, WHATIF_SCHEMA)  # fmt: skip
    for schema in schemas:
        for name in schema.names:
            assert name in documented or any(p.fullmatch(name) for p in patterns), (
                f"{schema.name}: column {name} not documented in data/README.md"
            )


def test_a_run_takes_its_heads_logit_scale_and_a_bad_scale_is_refused():
    cfg = CCWNetConfig(head_logit_scales=(("attention", 10.0),))
    assert cfg.run_config("attention", 2, 0.05).logit_scale == 10.0
    run = cfg.run_config("cbm", 2, 0.05)
    assert (run.logit_scale, run.head, run.seed, run.lambda_align) == (1.0, "cbm", 2, 0.05)
    with pytest.raises(ValueError, match="names 'transformer'"):
        CCWNetConfig(head_logit_scales=(("transformer", 2.0),))
    with pytest.raises(ValueError, match="attention must be > 0"):
        CCWNetConfig(head_logit_scales=(("attention", -1.0),))


def test_latent_layers_are_checked_against_the_experts_depth_and_give_the_latent_width():
    default, smoke = get_profile("default"), get_profile("smoke")
    assert default.latent_width == default.expert.hidden[0] + default.expert.latent_dim
    assert smoke.latent_width == smoke.expert.hidden[0] + smoke.expert.latent_dim
    paper_cut = dataclasses.replace(default.rollouts, latent_layers=(-1,))
    assert dataclasses.replace(default, rollouts=paper_cut).latent_width == default.expert.latent_dim
    for layers in [(0,), (3, -1), (0, 0, -1)]:
        bad = dataclasses.replace(default.rollouts, latent_layers=layers)
        with pytest.raises(ValueError, match=r"RolloutConfig\.latent_layers must name"):
            dataclasses.replace(default, rollouts=bad)
