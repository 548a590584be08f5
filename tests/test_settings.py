"""Every setting carries its rule in its annotation (fieldrules), checked where it enters:
pipeline/profiles.py, a stage's record, SET=/--set, and a lower package's settings made alone."""

from __future__ import annotations

import dataclasses
import json
import re
import typing
from typing import Annotated, Literal

import pytest
from annotated_types import Ge, Gt, Interval, Unit

import fieldrules
from aircraft.planner import PlannerConfig
from aircraft.trail_env import TrailConfig
from fieldrules import Distinct, Free, NonEmpty, Span
from pipeline import overrides, profiles
from pipeline.config import ExpertConfig, LabelConfig, Profile
from pipeline.infra import provenance
from pipeline.infra.artifacts import ArtifactError
from pipeline.overrides import to_json
from pipeline.profiles import PROFILES, get_profile


def _settings_classes(cls: type, seen: dict[str, type]) -> dict[str, type]:
    seen[cls.__name__] = cls
    for f in dataclasses.fields(cls):
        tp = typing.get_type_hints(cls)[f.name]
        for t in (tp, *typing.get_args(tp)):
            if dataclasses.is_dataclass(t) and t.__name__ not in seen:
                _settings_classes(t, seen)
    return seen


def test_every_settings_class_a_profile_reaches_is_checked_by_its_annotations():
    classes = _settings_classes(Profile, {})
    assert {
        "TrailConfig",
        "Cone",
        "PlanConfig",
        "PlannerConfig",
        "ChaseModel",
        "TrainConfig",
    } <= set(classes)
    for name, cls in classes.items():
        hints = typing.get_type_hints(cls, include_extras=True)
        unruled = [
            f.name for f in dataclasses.fields(cls) if not fieldrules.is_ruled(hints[f.name])
        ]
        assert not unruled, f"{name}: {unruled}"
        assert cls.__post_init__.__qualname__.startswith("settings."), (
            f"{name} is not a @settings class"
        )


def test_a_settings_class_with_a_field_of_no_rule_is_refused_when_defined():
    with pytest.raises(TypeError, match=r"^Loose.width: its annotation states no rule"):

        @fieldrules.settings
        class Loose:
            name: Annotated[str, Free()] = "x"
            width: int = 3


@fieldrules.settings
class _Hand:
    """A hand-built settings class: each rule's words and its test, known in advance."""

    rate: Annotated[float, Gt(0), Unit("Hz")] = 1.0
    share: Annotated[float, Interval(gt=0, le=1)] = 0.5
    kind: Literal["a", "b"] = "a"
    band: Span[Annotated[float, Ge(0), Unit("ft")]] = (1.0, 2.0)
    widths: NonEmpty[Annotated[int, Ge(1)]] = (4,)
    seeds: Distinct[Annotated[int, Ge(0)]] = (0,)
    limit: Annotated[float, Gt(0)] | None = None
    signed: Annotated[float, Free()] = -1.0
    on: bool = True

    def __post_init__(self) -> None:
        if self.rate > 100 * self.share:
            raise ValueError("rate too high for share")


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("rate", 0.0, "_Hand.rate = 0.0: must be > 0 Hz"),
        ("rate", "x", "_Hand.rate = 'x': must be a finite number"),
        ("rate", float("nan"), "_Hand.rate = nan: must be a finite number"),
        ("share", 0.0, "_Hand.share = 0.0: must be in (0, 1]"),
        ("share", 1.5, "_Hand.share = 1.5: must be in (0, 1]"),
        ("kind", "c", "_Hand.kind = 'c': must be one of a, b"),
        (
            "band",
            (2.0, 1.0),
            "_Hand.band = (2.0, 1.0): must be (low, high) with low <= high, each >= 0 ft",
        ),
        (
            "band",
            (-1.0, 1.0),
            "_Hand.band = (-1.0, 1.0): must be (low, high) with low <= high, each >= 0 ft",
        ),
        ("band", (1.0,), "_Hand.band = (1.0,): must be 2 values"),
        ("widths", (), "_Hand.widths = (): must be one or more values, each >= 1"),
        ("widths", (4, 0), "_Hand.widths = (4, 0): must be one or more values, each >= 1"),
        (
            "widths",
            (4, 2.5),
            "_Hand.widths = (4, 2.5): must be a list of values, each a whole number",
        ),
        (
            "seeds",
            (1, 1),
            "_Hand.seeds = (1, 1): must be distinct values, one or more values, each >= 0",
        ),
        ("limit", -1.0, "_Hand.limit = -1.0: must be > 0"),
        ("on", 1, "_Hand.on = 1: must be true or false"),
    ],
)
def test_each_rule_refuses_what_it_says_in_one_line(field, value, message):
    with pytest.raises(ValueError) as err:
        _Hand(**{field: value})
    assert str(err.value) == message


def test_values_within_the_rules_pass_and_a_cross_field_check_still_runs():
    made = _Hand(
        rate=50.0,
        share=1.0,
        kind="b",
        band=(0.0, 0.0),
        widths=(1, 2),
        seeds=(3, 1),
        limit=2.0,
        signed=-1e9,
        on=False,
    )
    assert made.limit == 2.0
    with pytest.raises(ValueError, match="rate too high for share"):
        _Hand(rate=60.0, share=0.5)


@pytest.mark.parametrize(
    "key", ["ccwnet.train.head=capsule", "ccwnet.train.seed=3", "ccwnet.train.lambda_align=0.5"]
)
def test_an_override_of_a_field_every_run_replaces_is_refused_in_one_line(key):
    name = key.split("=")[0].rsplit(".", 1)[1]
    with pytest.raises(
        ValueError, match=rf"CCWNetConfig.train.{name} = .*: set per run from ccwnet\."
    ) as err:
        profiles.resolve_profile("smoke", [key])
    assert "\n" not in str(err.value)


def test_the_named_profiles_keep_their_own_rules():
    for profile in PROFILES.values():
        fieldrules.check_fields(profile)  # raises on any bad value


@pytest.mark.parametrize(
    ("section", "key", "value", "message"),
    [
        ("env", "episode_s", "twenty", "env.episode_s = 'twenty': must be a finite number"),
        ("env", "episode_s", -5.0, "env.episode_s = -5.0: must be > 0 s"),
        (
            "env",
            "range_ft",
            [1200.0, 800.0],
            "env.range_ft = [1200.0, 800.0]: must be (low, high) with low <= high",
        ),
        ("expert", "dagger_rounds", 2.5, "expert.dagger_rounds = 2.5: must be a whole number"),
        ("expert", "bc_epochs", True, "expert.bc_epochs = True: must be a whole number"),
        (
            "expert",
            "hidden",
            [32, "x"],
            "expert.hidden = [32, 'x']: must be a list of values, each a whole number",
        ),
    ],
)
def test_a_bad_value_in_a_stage_record_is_one_line_naming_the_setting(
    tmp_path, section, key, value, message
):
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
        overrides.from_dict(TrailConfig, record["profile"]["env"], "env.")


@pytest.mark.parametrize(
    ("build", "message"),
    [
        (
            lambda: Profile(name="smoke", env=TrailConfig(episode_s="twenty")),
            "TrailConfig.episode_s = 'twenty': must be a finite number",
        ),
        (
            lambda: Profile(name="smoke", labels=LabelConfig(climb_deadband_deg="x")),
            "LabelConfig.climb_deadband_deg = 'x': must be a finite number",
        ),
        (
            lambda: Profile(name="smoke", expert=ExpertConfig(n_envs=0)),
            "ExpertConfig.n_envs = 0: must be >= 1",
        ),
        # a lower package's settings check themselves, by the same rules
        (
            lambda: Profile(
                name="smoke", expert=ExpertConfig(planner=PlannerConfig(horizon_s="x"))
            ),
            "PlannerConfig.horizon_s = 'x': must be a finite number",
        ),
    ],
)
def test_a_bad_value_in_config_py_is_the_stamp_refreshs_one_line(
    monkeypatch, tmp_path, capsys, build, message
):
    monkeypatch.setitem(profiles._BUILDERS, "smoke", build)
    profiles._built.cache_clear()
    try:
        with pytest.raises(ValueError, match=re.escape(message)) as err:
            get_profile("smoke")
        assert str(err.value).startswith("profile 'smoke' (pipeline/profiles.py): ")
        with pytest.raises(SystemExit) as done:
            provenance.main(["--profile", "smoke", "--data", str(tmp_path)])
        assert done.value.code != 0
        out = capsys.readouterr()
        assert message in out.err and out.err.count("\n") == 1 and "Traceback" not in out.err
        assert not list(tmp_path.iterdir()), "a refused refresh writes no stamp"
    finally:
        monkeypatch.undo()
        profiles._built.cache_clear()
