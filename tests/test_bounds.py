"""Every setting is checked where it enters: pipeline/config.py, a stage's record, SET=/--set."""

from __future__ import annotations

import dataclasses
import json
import re
import typing

import pytest

from aircraft.planner import PlannerConfig
from aircraft.trail_env import TrailConfig
from pipeline import config
from pipeline.bounds import RULES
from pipeline.config import PROFILES, ExpertConfig, LabelConfig, Profile, get_profile, to_json
from pipeline.infra import provenance
from pipeline.infra.artifacts import ArtifactError


def _settings_classes(cls: type, seen: dict[str, type]) -> dict[str, type]:
    seen[cls.__name__] = cls
    for f in dataclasses.fields(cls):
        tp = typing.get_type_hints(cls)[f.name]
        for t in (tp, *typing.get_args(tp)):
            if dataclasses.is_dataclass(t) and t.__name__ not in seen:
                _settings_classes(t, seen)
    return seen


def test_every_setting_a_profile_reaches_has_exactly_one_rule():
    classes = _settings_classes(Profile, {})
    assert set(RULES) == set(classes), "a settings class without rules, or rules of no class"
    for name, cls in classes.items():
        hints = typing.get_type_hints(cls)
        leaves = {f.name for f in dataclasses.fields(cls) if not dataclasses.is_dataclass(hints[f.name])}
        assert set(RULES[name]) == leaves, f"{name}: rules {set(RULES[name]) ^ leaves} differ from its fields"


def test_the_named_profiles_keep_their_own_rules():
    for profile in PROFILES.values():
        config.check_fields(profile)  # raises on any bad value


@pytest.mark.parametrize(
    ("section", "key", "value", "message"),
    [
        ("env", "episode_s", "twenty", "env.episode_s = 'twenty': must be a finite number"),
        ("env", "episode_s", -5.0, "env.episode_s = -5.0: must be > 0 s"),
        ("env", "range_ft", [1200.0, 800.0],
         "env.range_ft = [1200.0, 800.0]: must be (low, high) with low <= high"),
        ("expert", "dagger_rounds", 2.5, "expert.dagger_rounds = 2.5: must be a whole number"),
        ("expert", "bc_epochs", True, "expert.bc_epochs = True: must be a whole number"),
        ("expert", "hidden", [32, "x"],
         "expert.hidden = [32, 'x']: must be a list of values, each a whole number"),
    ],
)  # fmt: skip
def test_a_bad_value_in_a_stage_record_is_one_line_naming_the_setting(tmp_path, section, key, value, message):
    smoke = get_profile("smoke")
    record = {"profile": json.loads(to_json(smoke))}
    record["profile"][section][key] = value
    path = tmp_path / "config.json"
    path.write_text(json.dumps(record))
    with pytest.raises(ArtifactError) as err:
        provenance.read_profile(path, "expert", smoke, ("env", "expert"))
    line = err.value.line()
    assert message in line and str(path) in line and "make expert" in line and "\n" not in line
    with pytest.raises(ArtifactError, match=re.escape(message)):
        provenance.read_profile(path, "expert")  # the whole record, too


def test_a_record_with_an_unknown_setting_or_broken_json_is_named():
    smoke = get_profile("smoke")
    record = {"profile": json.loads(to_json(smoke))}
    record["profile"]["env"]["episode_seconds"] = 5.0
    with pytest.raises(ValueError, match=r"env.episode_seconds: TrailConfig has no such setting"):
        config.from_dict(TrailConfig, record["profile"]["env"], "env.")


@pytest.mark.parametrize(
    ("build", "message"),
    [
        (lambda: Profile(name="smoke", env=TrailConfig(episode_s="twenty")),
         "env.episode_s = 'twenty': must be a finite number"),
        (lambda: Profile(name="smoke", labels=LabelConfig(climb_deadband_deg="x")),
         "LabelConfig.climb_deadband_deg = 'x': must be a finite number"),
        (lambda: Profile(name="smoke", expert=ExpertConfig(n_envs=0)), "ExpertConfig.n_envs = 0: must be >= 1"),
        # a lower package's own check meets the wrong type: still one line, naming the profile
        (lambda: Profile(name="smoke", expert=ExpertConfig(planner=PlannerConfig(horizon_s="x"))),
         "'>' not supported"),
    ],
)  # fmt: skip
def test_a_bad_value_in_config_py_is_the_stamp_refreshs_one_line(monkeypatch, tmp_path, capsys, build, message):
    monkeypatch.setitem(config._BUILDERS, "smoke", build)
    config._built.cache_clear()
    try:
        with pytest.raises(ValueError, match=re.escape(message)) as err:
            get_profile("smoke")
        assert str(err.value).startswith("profile 'smoke' (pipeline/config.py): ")
        with pytest.raises(SystemExit) as done:
            provenance.main(["--profile", "smoke", "--data", str(tmp_path)])
        assert done.value.code != 0
        out = capsys.readouterr()
        assert message in out.err and out.err.count("\n") == 1 and "Traceback" not in out.err
        assert not list(tmp_path.iterdir()), "a refused refresh writes no stamp"
    finally:
        monkeypatch.undo()
        config._built.cache_clear()
