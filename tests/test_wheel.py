"""The wheel installs one top-level package, ``omniball``, and its console script runs from it.

The source folders ``planner/``, ``drivers/``, ``server/`` and ``web/`` are generic names; the
wheel maps them under ``omniball.`` so they collide with no other distribution. The venv made
here holds only the wheel: its third-party dependencies are borrowed from the test venv by a
path entry, which adds directories to ``sys.path`` without running the editable install's hook,
so ``omniball`` can only come from the wheel.
"""

from __future__ import annotations

import shutil
import site
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ("pyproject.toml", "README.md", "LICENSE", "_omniball", "planner", "drivers", "server", "web")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # Built from a copy so the build's own build/ and egg-info never touch the tree.
    src = tmp_path_factory.mktemp("src")
    for name in SOURCES:
        path = ROOT / name
        if path.is_dir():
            shutil.copytree(path, src / name, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy2(path, src / name)
    out = tmp_path_factory.mktemp("dist")
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation",
         "--wheel-dir", str(out), str(src)],
        check=True, capture_output=True, timeout=300,
    )  # fmt: skip
    (built,) = out.glob("omniball-*.whl")
    return built


def test_the_wheel_holds_only_omniball_and_its_dist_info(wheel: Path) -> None:
    names = zipfile.ZipFile(wheel).namelist()
    tops = {name.split("/")[0] for name in names}
    assert tops == {"omniball", f"{wheel.name.split('-')[0]}-{wheel.name.split('-')[1]}.dist-info"}
    for package in ("planner", "drivers", "server", "web"):
        assert f"omniball/{package}/__init__.py" in names
    # Data and markers the installed package needs at run time.
    assert "omniball/py.typed" in names
    assert "omniball/web/static/teleop.js" in names
    # Every source module of the tree is in the wheel (a sub-package missing from pyproject's
    # list would be silently left out).
    for folder in ("planner", "drivers", "server", "web"):
        for path in (ROOT / folder).rglob("*.py"):
            assert f"omniball/{path.relative_to(ROOT).as_posix()}" in names, path


def test_the_console_script_runs_from_a_venv_of_the_wheel_alone(wheel: Path, tmp_path: Path) -> None:
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(venv / "bin" / "python"), "install", "--quiet",
         "--no-deps", "--no-index", str(wheel)],
        check=True, capture_output=True, timeout=300,
    )  # fmt: skip
    purelib = subprocess.run(
        [str(venv / "bin" / "python"), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True, capture_output=True, text=True,
    ).stdout.strip()  # fmt: skip
    (Path(purelib) / "borrowed_dependencies.pth").write_text("\n".join(site.getsitepackages()) + "\n")

    where = subprocess.run(
        [str(venv / "bin" / "python"), "-c", "import omniball.server.cli as m; print(m.__file__)"],
        check=True, capture_output=True, text=True, cwd=tmp_path,
    ).stdout.strip()  # fmt: skip
    assert where.startswith(str(venv)), where

    shutil.copy2(ROOT / "examples" / "line_3m.json", tmp_path / "line.json")
    helped = subprocess.run(
        [str(venv / "bin" / "omniball"), "--help"], capture_output=True, text=True, cwd=tmp_path, timeout=60
    )
    assert helped.returncode == 0, helped.stderr
    assert "serve" in helped.stdout
    planned = subprocess.run(
        [str(venv / "bin" / "omniball"), "plan", "line.json", "--json"],
        capture_output=True, text=True, cwd=tmp_path, timeout=60,
    )  # fmt: skip
    assert planned.returncode == 0, planned.stderr
    assert planned.stdout.lstrip().startswith("{")
