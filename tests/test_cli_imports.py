"""The CLI starts without the server: ``omniball --help`` and ``omniball plan`` import no web
framework, no 3D server, no OpenCV (issue 18; the timing is ``bench/cli_bench.py``).

The imports are read from the real ``omniball`` script's ``-X importtime`` output
(``PYTHONPROFILEIMPORTTIME=1``), so every module the process loads counts, lazily imported or not.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from omniball.server.cli import build_parser
from omniball.server.commands import registry

ROOT = Path(__file__).resolve().parent.parent
OMNIBALL = str(Path(sys.executable).parent / "omniball")
#: Never imported by a command that does not need them.
HEAVY = ("fastapi", "starlette", "pydantic", "viser", "uvicorn", "cv2", "websockets")


def imported_modules(argv: list[str]) -> set[str]:
    """Every module the process ``argv`` imports (top-level package names included)."""
    env = {**os.environ, "PYTHONPROFILEIMPORTTIME": "1"}
    proc = subprocess.run(argv, capture_output=True, text=True, env=env, cwd=ROOT, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    names = set()
    for line in proc.stderr.splitlines():
        if line.startswith("import time:") and "cumulative" not in line:
            name = line.rsplit("|", 1)[1].strip()
            names.update({name, name.split(".")[0]})
    assert "omniball.server.cli" in names  # the output is really the import profile
    return names


def test_help_imports_no_command_module_and_no_numpy() -> None:
    names = imported_modules([OMNIBALL, "--help"])
    assert not names & set(HEAVY)
    assert "numpy" not in names
    assert not {n for n in names if n.startswith("omniball.server.commands.") and n.endswith("_cmd")}


def test_plan_imports_only_the_planner() -> None:
    names = imported_modules([OMNIBALL, "plan", "examples/line_3m.json", "--json"])
    assert not names & set(HEAVY)
    assert "omniball.server.commands.plan_cmd" in names
    assert not {n for n in names if n.startswith(("omniball.server.", "omniball.drivers.sim"))} - {
        "omniball.server.cli",
        "omniball.server.errors",
        "omniball.server.inputs",
        "omniball.server.plan_json",
        "omniball.server.commands",
        "omniball.server.commands.registry",
        "omniball.server.commands.plan_cmd",
    }


def test_a_virtual_experiment_imports_no_console(tmp_path: Path) -> None:
    # The virtual clock needs the simulator, the planner and the storage; not the console,
    # its web framework, 3D server, camera or serial port (they are for --live).
    db = str(tmp_path / "x.db")
    names = imported_modules([OMNIBALL, "experiment", "rotate90", "--repeat", "1", "--db", db, "--json"])
    assert "omniball.server.commands.experiment_cmd" in names
    assert not names & {*HEAVY, "serial", "foxglove", "basicmicro"}
    console = ("omniball.server.console", "omniball.server.http", "omniball.server.foxglove", "omniball.web")
    # The settings (for the arena) read a floor-plan PNG with web/floor_plan.py: numpy only.
    assert not {n for n in names if n.startswith(console)} - {"omniball.web", "omniball.web.floor_plan"}


def test_importing_cli_and_building_the_parser_loads_no_server() -> None:
    code = (
        "import sys; from omniball.server.cli import build_parser; build_parser(); "
        "print(' '.join(sorted(sys.modules)))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    loaded = set(out.split())
    assert not loaded & set(HEAVY)
    assert "numpy" not in loaded


def test_every_command_module_is_registered_once() -> None:
    modules = {p.stem for p in (ROOT / "server" / "commands").glob("*_cmd.py")}
    assert sorted(c.module for c in registry.COMMANDS) == sorted(modules)
    assert len({c.name for c in registry.COMMANDS}) == len(registry.COMMANDS)


@pytest.mark.parametrize("command", registry.COMMANDS, ids=lambda c: c.name)
def test_a_command_gets_its_arguments_when_parsed(command: registry.Command) -> None:
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert sub.choices is not None
    child = sub.choices[command.name]  # type: ignore[index]
    assert child.format_help().startswith(f"usage: omniball {command.name}")
    # Configured once: its arguments are there, and a second format adds none.
    assert len(child._actions) > 1
    count = len(child._actions)
    child.format_help()
    assert len(child._actions) == count
    assert child.get_default("handler") is not None or any(
        a.dest.endswith("_command") for a in child._actions
    )
