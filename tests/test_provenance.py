"""Provenance: stamps that change exactly with a stage's settings or code, records that say
how each artifact was made, and the refusal of inputs made under another profile."""

import json
import shutil
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from pipeline.infra import codehash, provenance
from pipeline.infra.artifacts import ArtifactError
from pipeline.infra.graph import STAGES
from pipeline.infra.provenance import check_upstream, refresh, stamp, stamp_path
from pipeline.profiles import get_profile

SMOKE = get_profile("smoke")


def _changed(edited) -> list[str]:
    return [s for s in STAGES if stamp(edited, s)["id"] != stamp(SMOKE, s)["id"]]


def test_a_setting_changes_the_stamps_of_its_stage_and_those_after_it():
    rollouts = replace(SMOKE, rollouts=replace(SMOKE.rollouts, samples=1_100))
    assert _changed(rollouts) == ["rollouts", "labels", "donors", "ccwnet", "evaluate", "report"]
    longer = replace(
        SMOKE, ccwnet=replace(SMOKE.ccwnet, train=replace(SMOKE.ccwnet.train, epochs=4))
    )
    assert _changed(longer) == ["ccwnet", "evaluate", "report"]  # the donors stay
    wider = replace(
        SMOKE, ccwnet=replace(SMOKE.ccwnet, train=replace(SMOKE.ccwnet.train, caliper=2.0))
    )
    assert _changed(wider) == ["donors", "ccwnet", "evaluate", "report"]
    report = replace(SMOKE, report=replace(SMOKE.report, alpha=0.1))
    assert _changed(report) == ["report"]
    evaluate = replace(SMOKE, evaluate=replace(SMOKE.evaluate, explain_seeds=(1,)))
    assert _changed(evaluate) == ["evaluate", "report"]
    assert _changed(replace(SMOKE, env=replace(SMOKE.env, episode_s=21.0))) == list(STAGES)


def test_parallelism_is_not_a_setting_of_the_results():
    faster = replace(
        SMOKE,
        rollouts=replace(SMOKE.rollouts, n_workers=7),
        ccwnet=replace(SMOKE.ccwnet, workers=5),
    )
    assert _changed(faster) == []


def test_code_hashes_follow_the_imports_and_ignore_docs(tmp_path, monkeypatch):
    hashes = codehash.code_hashes("pipeline.stages.labels")
    assert "pipeline.concepts" in hashes and "aircraft.geometry" in hashes
    assert "pipeline.stages.ccwnet" not in hashes and "pipeline.config" not in hashes
    root = tmp_path / "root"
    shutil.copytree(codehash.ROOT / "pipeline", root / "pipeline")
    shutil.copytree(codehash.ROOT / "aircraft", root / "aircraft")
    shutil.copytree(codehash.ROOT / "ccwnet", root / "ccwnet")
    shutil.copytree(codehash.ROOT / "fieldrules", root / "fieldrules")
    monkeypatch.setattr(codehash, "ROOT", root)

    def hashes_now():
        codehash.code_hashes.cache_clear()
        return codehash.code_hashes("pipeline.stages.labels")

    concepts = root / "pipeline" / "concepts.py"
    text = concepts.read_text()
    concepts.write_text(text.replace('"""', '"""Edited. ', 1) + "\n# a comment\n")
    assert hashes_now() == hashes  # docs and comments are not code
    concepts.write_text(text + "\nEXTRA = 1\n")
    assert hashes_now()["pipeline.concepts"] != hashes["pipeline.concepts"]
    codehash.code_hashes.cache_clear()


def test_code_hashes_resolve_names_a_package_only_gathers():
    """`from ccwnet import ConceptSpec` depends on ccwnet.spec, not on all of ccwnet: editing
    the wrapper's training or mediation must not rerun the expert, its rollouts or the labels."""
    code = {s: set(codehash.code_hashes(f"pipeline.stages.{s}")) for s in STAGES}
    assert not any(m.startswith("ccwnet") for m in code["expert"] | code["rollouts"])
    assert "ccwnet.spec" in code["labels"] and "ccwnet.mediation" not in code["labels"]
    assert {"ccwnet.mediation", "ccwnet.model", "ccwnet.cohort"} <= code["ccwnet"]
    assert "ccwnet" not in code["ccwnet"]  # its __init__ only gathers names
    assert "aircraft" in code["expert"]  # an __init__ with code of its own (the registration)
    assert codehash._defining("ccwnet", "TrainConfig") == "ccwnet.config"
    assert codehash._defining("pipeline.reporting", "figures") == "pipeline.reporting.figures"
    assert codehash._defining("aircraft", "Cone") == "aircraft"


def test_refresh_writes_only_what_changed(tmp_path):
    assert refresh(SMOKE, tmp_path) == list(STAGES)
    times = {s: stamp_path(tmp_path, s).stat().st_mtime_ns for s in STAGES}
    assert refresh(SMOKE, tmp_path) == []
    assert {s: stamp_path(tmp_path, s).stat().st_mtime_ns for s in STAGES} == times
    edited = replace(SMOKE, labels=replace(SMOKE.labels, seed=5))
    assert refresh(edited, tmp_path) == ["labels", "donors", "ccwnet", "evaluate", "report"]


def test_records_refuse_another_profiles_inputs_and_changed_files(smoke, tmp_path):
    data = tmp_path / "smoke"
    shutil.copytree(smoke, data)
    check_upstream(SMOKE, data, "report")  # as made: accepted
    default = get_profile("default")
    with pytest.raises(
        ArtifactError, match="holds the data of profile 'smoke', not 'default'"
    ) as exc:
        check_upstream(default, data, "labels")
    assert exc.value.target == "" and "provenance" in str(
        exc.value.path
    )  # no remake: nothing is wrong
    shutil.rmtree(data / "provenance")  # no stamps: the upstream record still says whose it is
    with pytest.raises(
        ArtifactError, match="holds the data of profile 'smoke', not 'default'"
    ) as exc:
        check_upstream(default, data, "labels")
    assert exc.value.target == "" and exc.value.path.name == "rollouts.json"
    labels = data / "labels.parquet"
    labels.write_bytes(labels.read_bytes()[:-1] + b"\0")
    with pytest.raises(ArtifactError, match="is not the file labels wrote") as exc:
        check_upstream(SMOKE, data, "ccwnet")
    assert exc.value.target == "labels"


def test_every_record_holds_its_stamp_profile_and_hashes(smoke):
    for stage, spec in STAGES.items():
        record = json.loads((smoke / spec.record).read_text())
        assert record["stamp"]["id"] == stamp(SMOKE, stage)["id"]
        assert record["profile"]["name"] == "smoke"
        assert spec.target in record["outputs"]
        for rel, sha in record["outputs"].items():
            assert provenance.digest(smoke / rel) == sha
    assert set(json.loads((smoke / "ccwnet" / "config.json").read_text())["inputs"]) == {
        "rollouts",
        "labels",
        "donors",
    }


def test_show_and_the_report_print_the_stamps(project, smoke):
    text = (smoke / "report" / "REPORT.md").read_text()
    section = text[text.index("## Provenance") :]
    for stage in STAGES:
        assert f"- {stage}: made" in section
        assert stamp(SMOKE, stage)["id"] in section
    log = (project / "make_all.log").read_text()
    assert "Provenance:" in log and "evaluate: made" in log and "; current" in log


def test_profile_names_agree_with_the_makefile():
    from pipeline.profiles import PROFILES

    makefile = (Path(__file__).parents[1] / "Makefile").read_text()
    line = next(x for x in makefile.splitlines() if x.startswith("PROFILES :="))
    assert line.split(":=")[1].split() == list(PROFILES)


def _verify(data: Path, capsys) -> tuple[int, str, str]:
    """make verify on data, in this process: its exit status, stdout and stderr."""
    from pipeline.reporting import verify

    capsys.readouterr()
    try:
        verify.main(["--profile", "smoke", "--data", str(data)])
        code = 0
    except SystemExit as done:
        code = 1 if isinstance(done.code, str) else done.code or 0
        if isinstance(done.code, str):
            print(done.code, file=sys.stderr)
    out = capsys.readouterr()
    return code, out.out, out.err


def test_verify_holds_each_record_to_what_its_stage_leaves(smoke, tmp_path, capsys):
    """Against a missing, an extra and an edited file, a record written over a partial folder,
    and an empty folder; `make list` and `--show` say "edited" too."""
    from conftest import rerecord

    from pipeline.reporting.listing import _folder_lines
    from pipeline.tables.layout import declared

    data = tmp_path / "smoke"
    shutil.copytree(smoke, data)
    code, out, _ = _verify(data, capsys)
    drawn = sum((data / rel).is_file() for s in STAGES for rel in declared(SMOKE, s).optional)
    n = sum(len(declared(SMOKE, s).required) for s in STAGES) + drawn  # h5.png, h6.png
    assert code == 0 and f"all {n} files of the made stages are as their records say" in out
    # The race issue 42 saw: a run's model gone, and the record written without it.
    model = data / "ccwnet" / "attention-causal-s0" / "model.pt"
    model.unlink()
    rerecord(data, model)
    (data / "eval" / "notes.txt").write_text("mine\n")  # a stray file in a stage's folder
    labels = data / "labels.parquet"
    labels.write_bytes(labels.read_bytes()[:-1] + b"\0")  # edited, its record left alone
    history = data / "ccwnet" / "cbm-causal-s0" / "history.parquet"
    history.unlink()  # missing, though its record lists it
    code, out, err = _verify(data, capsys)
    assert code == 1 and "verify: ccwnet: 26 files as recorded, 2 problems" in out, out
    lines = err.strip().splitlines()
    remake = "(remake it: python -m pipeline.stages {} --profile smoke --data " + str(data) + ")"
    assert lines == [
        f"verify: error: {labels}: is not the file labels wrote (its SHA-256 differs from "
        f"{data / 'labels.json'}) {remake.format('labels')}",
        f"verify: error: {history}: not found, though config.json lists it {remake.format('ccwnet')}",
        f"verify: error: {model}: ccwnet leaves it, but ccwnet/config.json does not list it "
        f"(and it is not there) {remake.format('ccwnet')}",
        f"verify: error: {data / 'eval' / 'notes.txt'}: not part of evaluate: eval/config.json "
        f"does not list it {remake.format('evaluate')}",
    ], err
    states = "\n".join(_folder_lines(data, "smoke", ()))
    assert "labels    out of date" in states or "labels    current" in states
    assert "; edited since: labels.parquet (make verify names them all)" in states, states
    assert "; missing since: ccwnet/cbm-causal-s0/history.parquet" in states, states
    # A file the record lists that the stage never writes.
    rerecord(data, data / "eval" / "notes.txt")
    code, _, err = _verify(data, capsys)
    assert "notes.txt: listed in eval/config.json, but evaluate never writes it" in err
    # Nothing made, or no folder at all: a failure, not "all 0 files".
    for empty in (tmp_path / "empty", tmp_path / "absent"):
        (tmp_path / "empty").mkdir(exist_ok=True)
        code, out, err = _verify(empty, capsys)
        assert code == 1 and f"verify: error: {empty}: nothing made yet (make it: " in err
    assert not (tmp_path / "absent").exists()
