"""The codebase's shape: one-way package dependencies, stages that never import each other,
nothing that points outside the repository, and the example that wraps a foreign policy."""

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
STAGES = ("expert", "rollouts", "labels", "donors", "ccwnet", "evaluate", "report", "debrief")


def _imports(path: Path) -> set[str]:
    """Every module a file imports, absolute names."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
            names |= {f"{node.module}.{a.name}" for a in node.names}
    return names


def _package_imports(package: str) -> set[str]:
    return {m for p in (ROOT / package).rglob("*.py") for m in _imports(p)}


@pytest.mark.parametrize(("package", "forbidden"), [
    ("ccwnet", ("aircraft", "pipeline", "gymnasium", "jsbsim")),
    ("aircraft", ("ccwnet", "pipeline", "torch")),
])  # fmt: skip
def test_lower_packages_import_neither_each_other_nor_pipeline(package, forbidden):
    bad = {m for m in _package_imports(package) if m.split(".")[0] in forbidden}
    assert not bad, f"{package} imports {sorted(bad)}"


def test_each_make_target_is_a_stage_module_and_no_stage_imports_another():
    folder = ROOT / "pipeline" / "stages"
    assert {p.stem for p in folder.glob("*.py")} - {"__init__", "__main__"} == set(STAGES)
    makefile = (ROOT / "Makefile").read_text()
    for stage in STAGES:
        assert f"$(call STAGE,{stage})" in makefile
        others = {m for m in _imports(folder / f"{stage}.py") if m.startswith("pipeline.stages")}
        assert not others, f"stage {stage} imports {sorted(others)}"
    shared = {m for p in (ROOT / "pipeline").glob("*.py") for m in _imports(p)}
    assert not {m for m in shared if m.startswith("pipeline.stages")}, "a shared module imports a stage"


def _tracked_text_files() -> list[Path]:
    out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True)
    if out.returncode != 0:  # not a git checkout (a copied tree): every source file
        return [p for p in ROOT.rglob("*") if p.is_file() and ".venv" not in p.parts
                and "data" not in p.parts[len(ROOT.parts):][:1]]  # fmt: skip
    return [ROOT / line for line in out.stdout.splitlines()]


def test_no_tracked_file_points_outside_the_repository():
    up = re.escape("..") + r"/[\w./-]+"
    absolute = r"(?<![\w.])/(?:work|home|root|tmp/base|Users)/[\w./-]+"
    named = "|".join(re.escape(n) for n in ("DESIGN" + ".md", "issue " + "note", "shared/" + "notes"))
    pattern = re.compile(f"({up})|({absolute})|({named})")
    hits = []
    for path in _tracked_text_files():
        try:
            text = path.read_text()
        except (UnicodeDecodeError, FileNotFoundError):
            continue
        for m in pattern.finditer(text):
            if m.group(1):  # a relative path: fine while it stays inside the repository
                target = (path.parent / m.group(1)).resolve()
                if target.is_relative_to(ROOT.resolve()):
                    continue
            hits.append(f"{path.relative_to(ROOT)}: {m.group(0)}")
    assert not hits, "\n".join(hits)


def test_ccwnet_public_surface():
    import ccwnet

    assert all(hasattr(ccwnet, name) for name in ccwnet.__all__)
    for name in ("ConceptSpec", "CCWNet", "Cohort", "TrainConfig", "Dataset", "explain",
                 "References", "ReferenceSet", "interventional_effects", "load_model"):  # fmt: skip
        assert name in ccwnet.__all__


@pytest.mark.slow
def test_example_wraps_a_policy_that_is_not_an_aircraft():
    done = subprocess.run([sys.executable, str(ROOT / "examples" / "wrap_a_policy.py")],
                          capture_output=True, text=True, timeout=300, cwd=ROOT)  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    rows = {line.split()[0]: line.split()[1:] for line in done.stdout.splitlines()[1:]}
    assert set(rows) == {"baseline", "causal"}
    mse, acc_a, acc_b, align = (float(v) for v in rows["causal"])
    assert min(acc_a, acc_b) > 0.9 and mse < 0.2
    # The causal loss moves the explanation towards the data's interventional effects.
    assert align > float(rows["baseline"][3]) + 0.1
