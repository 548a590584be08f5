"""The project as others install it: a wheel of the tracked files holds every module and the model
files, and a non-editable install of it runs the stages' command line from outside the checkout."""

import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
PACKAGES = ("aircraft", "ccwnet", "fieldrules", "pipeline")


def _tracked() -> list[str]:
    """The files a clone of this checkout would hold once its changes are committed: tracked
    and new files that git does not ignore, as they are in the working tree."""
    done = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    if done.returncode != 0:
        pytest.skip("not a git checkout: the tracked files are unknown")
    return [p for p in done.stdout.splitlines() if (ROOT / p).is_file()]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """A wheel built from a copy of the tracked files alone (what a fresh clone holds)."""
    tree = tmp_path_factory.mktemp("clone")
    for rel in _tracked():
        (tree / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / rel, tree / rel)
    out = tmp_path_factory.mktemp("wheel")
    built = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--quiet",
            "--no-deps",
            "--no-build-isolation",
            "--wheel-dir",
            str(out),
            str(tree),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert built.returncode == 0, built.stderr[-2000:]
    (found,) = out.glob("*.whl")
    return found


def test_the_wheel_holds_every_tracked_module_and_the_model_files(wheel):
    tracked = _tracked()
    wanted = {p for p in tracked if p.split("/")[0] in PACKAGES and p.endswith((".py", ".xml"))}
    assert any(p.startswith("aircraft/models/") and p.endswith(".xml") for p in wanted)
    held = set(zipfile.ZipFile(wheel).namelist())
    assert wanted - held == set(), f"missing from the wheel: {sorted(wanted - held)}"


def test_a_non_editable_install_runs_the_stages_help_outside_the_checkout(wheel, tmp_path):
    # A bare venv holding the wheel alone; the dependencies come from this venv's site-packages
    # through a path file (whose own path files, the editable install's among them, stay unread).
    fresh = tmp_path / "fresh"
    subprocess.run([sys._base_executable, "-m", "venv", "--without-pip", str(fresh)], check=True)
    python = fresh / "bin" / "python"
    site = Path(
        subprocess.run(
            [str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    )
    installed = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "--quiet",
            "--no-deps",
            "--no-index",
            "--target",
            str(site),
            str(wheel),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert installed.returncode == 0, installed.stderr[-2000:]
    (site / "dependencies.pth").write_text(sysconfig.get_path("purelib") + "\n")
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    where = subprocess.run(
        [
            str(python),
            "-c",
            "import pipeline.infra.cli, aircraft.f16 as f; "
            "print(pipeline.__file__); print(f._AUTOPILOT_XML.is_file())",
        ],
        cwd=outside,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert where.returncode == 0, where.stderr[-2000:]
    module, model_there = where.stdout.split()
    assert Path(module).is_relative_to(site) and model_there == "True"
    helped = subprocess.run(
        [str(python), "-m", "pipeline.stages", "--help"],
        cwd=outside,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert helped.returncode == 0, helped.stderr[-2000:]
    assert (
        helped.stdout.startswith("usage: python -m pipeline.stages") and "ccwnet" in helped.stdout
    )
