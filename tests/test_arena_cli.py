"""The arena on the command line: ``omniball simulate``, ``experiment`` (virtual and ``--live``)
and ``calibrate`` refuse a run outside it with one line on stderr and exit code 2, before
anything runs (the real CLI in a subprocess; ``--live`` on the simulator behind its pty)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OMNIBALL = [sys.executable, "-m", "omniball.server.cli"]
WHERE = "is outside the arena (±10 m less the robot's 0.25 m radius)"


def _cli(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    full = {k: v for k, v in os.environ.items() if not k.startswith("OMNIBALL_")}
    full.update(env or {})
    return subprocess.run(
        [*OMNIBALL, *args], cwd=ROOT, capture_output=True, text=True, timeout=120.0, env=full
    )


def _waypoints(tmp_path: Path, *xs: float) -> str:
    path = tmp_path / "far.json"
    path.write_text(json.dumps({"waypoints": [{"x_m": x, "y_m": 0.0, "heading_deg": 0.0} for x in xs]}))
    return str(path)


def _one_line(r: subprocess.CompletedProcess[str], expected: str) -> None:
    assert r.returncode == 2, (r.returncode, r.stdout[-500:], r.stderr[-2000:])
    lines = r.stderr.strip().splitlines()
    assert lines == [expected], r.stderr[-2000:]


def test_simulate_refuses_a_waypoint_outside_the_arena(tmp_path: Path) -> None:
    r = _cli("simulate", _waypoints(tmp_path, 0.0, 3.0, 100.0))
    _one_line(r, f"error: waypoint 2 (100.00, 0.00) m {WHERE}")
    assert r.stdout == ""


def test_experiment_refuses_a_path_outside_the_arena(tmp_path: Path) -> None:
    db = tmp_path / "exp.db"
    r = _cli("experiment", _waypoints(tmp_path, 0.0, 9.9), "--repeat", "1", "--db", str(db))
    _one_line(r, f"error: experiment {str(tmp_path / 'far.json')!r}: far: waypoint 1 (9.90, 0.00) m {WHERE}")


def test_experiment_live_refuses_before_the_robot_moves(tmp_path: Path) -> None:
    db = tmp_path / "live.db"
    r = _cli("experiment", _waypoints(tmp_path, 0.0, 9.9), "--live", "--repeat", "1", "--db", str(db))
    assert r.returncode == 2, (r.stdout[-500:], r.stderr[-2000:])
    line = r.stderr.strip().splitlines()[-1]
    assert line.startswith("error: experiment ") and "far: waypoint 1 (9.90, 0.00) m" in line, line
    assert WHERE in line and "enlarge the arena" in line, line
    # Nothing drove: no run of any kind was stored.
    import sqlite3

    with sqlite3.connect(db) as con:
        assert con.execute("select count(*) from runs").fetchone() == (0,)


def test_calibrate_refuses_when_the_paper_experiments_do_not_fit(tmp_path: Path) -> None:
    db = tmp_path / "cal.db"
    r = _cli(
        "calibrate", "--repeat", "1", "--max-iterations", "1", "--db", str(db),
        env={"OMNIBALL_ARENA_HALF_SIZE_M": "2.0"},
    )  # fmt: skip
    assert r.returncode == 2, (r.stdout[-500:], r.stderr[-2000:])
    line = r.stderr.strip().splitlines()[-1]
    assert "line3m: waypoint 1 (3.00, 0.00) m is outside the arena (±2 m" in line, line
