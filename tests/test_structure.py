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


@pytest.mark.parametrize(
    ("package", "forbidden"),
    [
        ("ccwnet", ("aircraft", "pipeline", "gymnasium", "jsbsim")),
        ("aircraft", ("ccwnet", "pipeline", "torch")),
        ("fieldrules", ("aircraft", "ccwnet", "pipeline")),
    ],
)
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
    shared = {
        m for p in (ROOT / "pipeline").rglob("*.py") if "stages" not in p.parts for m in _imports(p)
    }
    assert not {m for m in shared if m.startswith("pipeline.stages")}, (
        "a shared module imports a stage"
    )


ROOMS = (
    "concepts",
    "config",
    "overrides",
    "profiles",
    "infra",
    "tables",
    "flying",
    "learning",
    "reporting",
    "stages",
)
"""pipeline's rooms, lowest first: a module imports only from its own room or lower ones."""


def _pipeline_graph(package: str = "pipeline") -> dict[str, set[str]]:
    """module -> the package's modules it imports (any depth, TYPE_CHECKING included)."""
    modules = {
        ".".join(p.relative_to(ROOT).with_suffix("").parts): p
        for p in (ROOT / package).rglob("*.py")
        if p.name != "__init__.py"
    }
    return {m: {n for n in _imports(p) if n in modules} - {m} for m, p in modules.items()}


def _assert_no_cycle(graph: dict[str, set[str]]) -> None:
    done: set[str] = set()

    def visit(m: str, path: tuple[str, ...]) -> None:
        assert m not in path, "import cycle: " + " -> ".join((*path[path.index(m) :], m))
        if m not in done:
            for n in sorted(graph[m]):
                visit(n, (*path, m))
            done.add(m)

    for m in sorted(graph):
        visit(m, ())


@pytest.mark.parametrize("package", ["ccwnet", "aircraft"])
def test_no_module_of_the_lower_packages_imports_in_a_cycle(package):
    _assert_no_cycle(_pipeline_graph(package))


def test_pipeline_rooms_import_only_downwards_and_nothing_imports_in_a_cycle():
    graph = _pipeline_graph()
    assert {m.split(".")[1] for m in graph} == set(ROOMS), "a module outside the rooms"
    rank = {m: ROOMS.index(m.split(".")[1]) for m in graph}
    upward = [f"{m} -> {n}" for m, deps in graph.items() for n in deps if rank[n] > rank[m]]
    assert not upward, "imports from a higher room: " + ", ".join(sorted(upward))
    _assert_no_cycle(graph)


def test_the_room_check_sees_an_upward_import_and_a_cycle(tmp_path, monkeypatch):
    """The check above on a hand-built tree: it must not pass an import it cannot see."""
    tree = {
        "pipeline/infra/a.py": "from pipeline.flying.b import X\n",
        "pipeline/flying/b.py": "from pipeline.flying.c import Y\n",
        "pipeline/flying/c.py": "def f():\n    from pipeline.flying.b import X\n",
    }
    for rel, text in tree.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    graph = _pipeline_graph()
    assert graph["pipeline.infra.a"] == {"pipeline.flying.b"}
    assert graph["pipeline.flying.c"] == {"pipeline.flying.b"}
    monkeypatch.setattr(sys.modules[__name__], "ROOMS", ("infra", "flying"))
    with pytest.raises(
        AssertionError, match=re.escape("higher room: pipeline.infra.a -> pipeline.flying.b")
    ):
        test_pipeline_rooms_import_only_downwards_and_nothing_imports_in_a_cycle()
    (tmp_path / "pipeline/infra/a.py").write_text("")
    with pytest.raises(AssertionError, match="import cycle"):
        test_pipeline_rooms_import_only_downwards_and_nothing_imports_in_a_cycle()


def _tracked_text_files() -> list[Path]:
    out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True)
    if out.returncode != 0:  # not a git checkout (a copied tree): every source file
        return [
            p
            for p in ROOT.rglob("*")
            if p.is_file()
            and ".venv" not in p.parts
            and "data" not in p.parts[len(ROOT.parts) :][:1]
        ]
    return [ROOT / line for line in out.stdout.splitlines()]


def test_no_tracked_file_points_outside_the_repository():
    up = re.escape("..") + r"/[\w./-]+"
    absolute = r"(?<![\w.])/(?:work|home|root|tmp/base|Users)/[\w./-]+"
    named = "|".join(
        re.escape(n) for n in ("DESIGN" + ".md", "issue " + "note", "shared/" + "notes")
    )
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


def test_ccwnet_public_surface_is_the_wrapping_workflow():
    import ccwnet

    assert all(hasattr(ccwnet, name) for name in ccwnet.__all__)
    assert set(ccwnet.__all__) == {
        "CCWNet",
        "Cohort",
        "ConceptSpec",
        "Dataset",
        "Explanation",
        "HEADS",
        "TrainConfig",
        "Wrapper",
        "load_model",
        "save_model",
    }
    example = (ROOT / "examples" / "wrap_a_policy.py").read_text()
    assert "cohort.wrapper(" in example and ".explain(" in example and ".metrics(" in example


@pytest.mark.slow
def test_example_wraps_a_policy_that_is_not_an_aircraft():
    done = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "wrap_a_policy.py")],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    table, _, explained = done.stdout.partition("\n\n")
    rows = {line.split()[0]: line.split()[1:] for line in table.splitlines()[1:]}
    assert "first test row" in explained and len(explained.splitlines()) == 3  # two active concepts
    assert set(rows) == {"baseline", "causal"}
    mse, acc_a, acc_b, align = (float(v) for v in rows["causal"])
    assert min(acc_a, acc_b) > 0.9 and mse < 0.2
    # The causal loss moves the explanation towards the data's interventional effects.
    assert align > float(rows["baseline"][3]) + 0.1


def test_the_makefile_declares_the_stage_graph_that_provenance_does():
    """One graph: each stage's Make rule builds STAGES' target from its upstream stages' targets
    and its own stamp, so that Make and the provenance checks can never disagree."""
    from pipeline.infra.graph import STAGES as GRAPH

    makefile = (ROOT / "Makefile").read_text()
    paths = dict(re.findall(r"^([A-Z]+) := \$\(DATA\)/(\S+)$", makefile, re.M))
    stage_of = {
        var: name for name, s in GRAPH.items() for var, path in paths.items() if path == s.target
    }
    assert set(stage_of.values()) == set(GRAPH), f"Make variables for {sorted(GRAPH)}: {paths}"
    for var, name in stage_of.items():
        rule = re.search(rf"^\$\({var}\): ([^|\n]*)", makefile, re.M)
        assert rule, f"no rule builds $({var}) ({name})"
        prereqs = rule.group(1).split()
        assert f"$(call STAMP,{name})" in rule.group(1), f"{name}'s rule omits its stamp"
        upstream = {
            stage_of[p[2:-1]] for p in prereqs if p.startswith("$(") and p[2:-1] in stage_of
        }
        assert upstream == set(GRAPH[name].upstream), f"{name}: Make {sorted(upstream)}"
        assert re.search(
            rf"^\t\$\(call STAGE,{name}\)$", makefile[rule.end() :].split("\n\n")[0], re.M
        )
