"""Profiles: frozen, named, serialisable, and seeds kept apart."""

import dataclasses
import json
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from pipeline.config import CCWNetConfig
from pipeline.overrides import to_json
from pipeline.profiles import PROFILES, get_profile

ROOT = Path(__file__).parents[1]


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

    from pipeline.infra.cli import TIMING_SCHEMA
    from pipeline.tables.ccwnet import RUNS_SCHEMA, history_schema
    from pipeline.tables.debrief import WHATIF_SCHEMA
    from pipeline.tables.evaluate import (
        CF_EXPLAINED_SCHEMA,
        CF_SENSITIVITY_SCHEMA,
        CLOSED_LOOP_SCHEMA,
        COUNTERFACTUALS_SCHEMA,
        FLIGHTS_SCHEMA,
        INTERVENTIONS_SCHEMA,
        METRICS_SCHEMA,
    )
    from pipeline.tables.expert import EVAL_SCHEMA, TRAINING_SCHEMA
    from pipeline.tables.labels import BALANCE_SCHEMA, LABEL_SCHEMA
    from pipeline.tables.report import SUMMARY_SCHEMA
    from pipeline.tables.rollouts import rollout_schema

    text = Path(__file__).parents[1].joinpath("data", "README.md").read_text()
    documented = set(re.findall(r"`([A-Za-z0-9_<>]+)`", text))
    # A documented `x_<name>` stands for x_ followed by one name.
    patterns = [re.compile(re.sub(r"<[a-z]+>", "[A-Za-z0-9_]+", d)) for d in documented if "<" in d]
    schemas = (
        TRAINING_SCHEMA,
        EVAL_SCHEMA,
        rollout_schema(2),
        LABEL_SCHEMA,
        BALANCE_SCHEMA,
        RUNS_SCHEMA,
        history_schema(),
        METRICS_SCHEMA,
        CLOSED_LOOP_SCHEMA,
        FLIGHTS_SCHEMA,
        SUMMARY_SCHEMA,
        TIMING_SCHEMA,
        INTERVENTIONS_SCHEMA,
        WHATIF_SCHEMA,
        COUNTERFACTUALS_SCHEMA,
        CF_EXPLAINED_SCHEMA,
        CF_SENSITIVITY_SCHEMA,
    )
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
    with pytest.raises(ValueError, match="names 'attention': must name heads of cbm"):
        CCWNetConfig(heads=("cbm",), head_costs=(("cbm", 1.0),))
    rule = "must be values, each (one of cbm, capsule, attention, > 0)"
    with pytest.raises(
        ValueError, match=re.escape(f"head_logit_scales = (('transformer', 2.0),): {rule}")
    ):
        CCWNetConfig(head_logit_scales=(("transformer", 2.0),))
    with pytest.raises(
        ValueError, match=re.escape(f"head_logit_scales = (('attention', -1.0),): {rule}")
    ):
        CCWNetConfig(head_logit_scales=(("attention", -1.0),))


def test_latent_layers_are_checked_against_the_experts_depth_and_give_the_latent_width():
    default, smoke = get_profile("default"), get_profile("smoke")
    assert default.latent_width == default.expert.hidden[0] + default.expert.latent_dim
    assert smoke.latent_width == smoke.expert.hidden[0] + smoke.expert.latent_dim
    paper_cut = dataclasses.replace(default.rollouts, latent_layers=(-1,))
    assert (
        dataclasses.replace(default, rollouts=paper_cut).latent_width == default.expert.latent_dim
    )
    for layers in [(0,), (3, -1), (0, 0, -1)]:
        bad = dataclasses.replace(default.rollouts, latent_layers=layers)
        with pytest.raises(ValueError, match=r"RolloutConfig\.latent_layers must name"):
            dataclasses.replace(default, rollouts=bad)


def test_a_setting_changes_by_key_typed_from_its_field_and_bad_ones_are_one_line():
    from pipeline.overrides import override
    from pipeline.profiles import get_profile

    base = get_profile("default")
    got = override(
        base,
        [
            "ccwnet.train.epochs=40",
            "labels.climb_deadband_deg=1",
            "ccwnet.seeds=0,1",
            "rollouts.latent_layers=-1",
            "expert.train_plan=none",
            'ccwnet.head_costs=[["cbm", 1], ["capsule", 2], ["attention", 1]]',
        ],
    )
    assert got.ccwnet.train.epochs == 40 and got.labels.climb_deadband_deg == 1.0
    assert got.ccwnet.seeds == (0, 1) and got.rollouts.latent_layers == (-1,)
    assert got.expert.train_plan is None
    assert got.ccwnet.head_costs == (("cbm", 1.0), ("capsule", 2.0), ("attention", 1.0))
    assert got.ccwnet.train.learning_rate == base.ccwnet.train.learning_rate  # the rest as it was
    for item, message in [
        (
            "ccwnet.train.epoch=3",
            "unknown setting 'ccwnet.train.epoch'; did you mean ccwnet.train.epochs",
        ),
        ("epochs=3", "did you mean ccwnet.train.epochs?"),
        ("ccwnet.train.epochs=2.5", "ccwnet.train.epochs = '2.5': must be a whole number"),
        ("env.episode_s=twenty", "env.episode_s = 'twenty': must be a number"),
        ("env.episode_s=-5", "env.episode_s = -5.0: must be > 0 s"),
        (
            "labels.climb_deadband_deg=-1",
            "labels.climb_deadband_deg = -1.0: must be in [0, 90] deg",
        ),
        ("ccwnet.train.compile=maybe", "must be true or false"),
        ("expert", "write a setting as key=value"),
        ("name=other", "unknown setting 'name'"),
    ]:
        with pytest.raises(ValueError, match=re.escape(message)) as err:
            override(base, [item])
        assert "\n" not in str(err.value)


def test_a_profile_with_changed_settings_has_a_folder_of_its_own_and_says_how_to_remake_it():
    import shlex

    from pipeline.overrides import from_dict, override_items, to_json
    from pipeline.profiles import resolve_profile

    costs = '[["cbm", 1], ["capsule", 2], ["attention", 1]]'
    items = override_items(f"ccwnet.train.epochs=40 'ccwnet.head_costs={costs}'")
    profile = resolve_profile("default", items)
    assert profile.base == "default" and profile.overrides == items
    assert profile.name.startswith("default+ccwnet.train.epochs-40+")
    assert re.fullmatch(r"[A-Za-z0-9._,+-]+", profile.name), (
        "a folder name safe in a path and in Make"
    )
    assert resolve_profile("default", items).name == profile.name  # the same folder every time
    assert resolve_profile("default", ["ccwnet.train.epochs=41"]).name != profile.name
    assert (
        len(resolve_profile("default", [f"ccwnet.seeds={','.join(map(str, range(40)))}"]).name)
        < 100
    )
    assert resolve_profile("default", []) is resolve_profile("default")  # no overrides: the profile
    # The commands it names give back the same items, through Make's SET and through --set.
    make_set = shlex.split(profile.make_args())[1].removeprefix("SET=")
    assert override_items(make_set) == items
    stage = shlex.split(profile.stage_args())
    assert tuple(stage[i + 1] for i, a in enumerate(stage) if a == "--set") == items
    assert from_dict(type(profile), json.loads(to_json(profile))) == profile  # records round-trip


def test_make_hands_set_to_python_without_a_shell_in_between():
    """A value that would end a shell quote and run a command stays a value."""
    try:
        done = subprocess.run(
            [
                "make",
                "-n",
                "-C",
                str(ROOT),
                "report",
                "PROFILE=smoke",
                "SET=debrief.run=x' ; touch INJECTED ; '",
            ],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert not (ROOT / "INJECTED").exists()
        assert "--data data/smoke+debrief.run-x_" in done.stdout, done.stdout + done.stderr
        bad = subprocess.run(
            ["make", "-n", "-C", str(ROOT), "report", "PROFILE=smoke", "SET=report.alph=0.1"],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert bad.returncode != 0
        assert "SET: unknown setting 'report.alph'; did you mean report.alpha" in bad.stderr
    finally:
        for path in ROOT.glob("data/smoke+debrief.run-x*"):
            shutil.rmtree(path)


def test_make_variables_reach_the_stage_as_typed_and_no_value_breaks_out(tmp_path):
    """RUN, FLIGHT, WHATIF and PARALLEL, with a quote that would end the shell's and a `$(shell)`
    that Make would run: the stage gets each as typed, and no command runs."""
    from pipeline.infra.cluster import BACKENDS

    shutil.copy(ROOT / "Makefile", tmp_path)
    (tmp_path / ".venv" / "bin").mkdir(parents=True)
    (tmp_path / "pyproject.toml").touch()
    (tmp_path / ".venv" / ".installed").touch()  # newer: no venv is built
    log = tmp_path / "argv.log"
    fake = tmp_path / ".venv" / "bin" / "python"  # records its arguments, one per line
    fake.write_text(
        f'#!/bin/sh\nfor a in "$@"; do printf \'%s\\n\' "$a" >> {log}; done\n'
        f"printf 'PARALLEL=%s\\n' \"$PARALLEL\" >> {log}\n"
    )
    fake.chmod(0o755)
    values = {
        "RUN": "cbm-causal-s0' ; touch INJECTED ; '",
        "FLIGHT": "$(shell touch INJECTED2)",
        "WHATIF": 'Lag@40:10" ; touch INJECTED3 ; "',
        "PARALLEL": "local",
    }
    done = subprocess.run(
        ["make", "-C", str(tmp_path), "debrief", "PROFILE=smoke"]
        + [f"{k}={v}" for k, v in values.items()],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    assert not list(tmp_path.glob("INJECTED*")) and not list(ROOT.glob("INJECTED*"))
    argv = log.read_text().splitlines()
    debrief = argv[len(argv) - 1 - argv[::-1].index("debrief") :]
    for flag, key in (("--run", "RUN"), ("--flight", "FLIGHT"), ("--whatif", "WHATIF")):
        assert debrief[debrief.index(flag) + 1] == values[key]
    assert argv[-1] == "PARALLEL=local", "PARALLEL reaches the stage's environment"
    bad = subprocess.run(
        ["make", "-C", str(tmp_path), "debrief", "PARALLEL=$(shell touch INJECTED4)"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode != 0 and "is not a backend; use one of: local ray" in bad.stderr
    assert not list(tmp_path.glob("INJECTED*"))
    makefile = (ROOT / "Makefile").read_text()
    assert f"BACKENDS := {' '.join(BACKENDS)}\n" in makefile, "Make's backends are cluster.BACKENDS"
