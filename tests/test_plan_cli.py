"""``omniball plan`` as a real subprocess: the --json object, the --csv file, and one-line errors."""

from __future__ import annotations

import csv
import itertools
import json
import math
import shutil
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples"


def omniball() -> list[str]:
    # The console script next to the running interpreter (.venv/bin/omniball).
    exe = Path(sys.executable).parent / "omniball"
    if exe.exists():
        return [str(exe)]
    found = shutil.which("omniball")
    if found is None:
        pytest.skip("omniball entry point is not installed")
    return [found]


def run(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*omniball(), "plan", *args], capture_output=True, text=True, cwd=cwd, timeout=60, check=False
    )


LINEAR_KEYS = {"case", "t1_s", "t2_s", "t3_s", "peak_m_s", "distance_m", "waypoint_radius_m"}
ANGULAR_KEYS = {"case", "t1_s", "t2_s", "t3_s", "peak_deg_s", "angle_deg", "waypoint_radius_deg"}


def test_json_output_for_3m_line() -> None:
    res = run(str(EXAMPLES / "line_3m.json"), "--json")
    assert res.returncode == 0, res.stderr
    assert res.stderr == ""
    out = json.loads(res.stdout)
    assert {"duration_s", "samples", "max_abs_pwm", "segments"} <= set(out)
    # Case I, hand arithmetic in test_profile: 4.10548 s, 412 samples at 10 ms, duty 1.143·0.625.
    assert out["duration_s"] == pytest.approx(4.1055, abs=1e-4)
    assert out["samples"] == 412
    assert out["max_abs_pwm"] == pytest.approx(1.143 * 0.625, rel=1e-9)
    assert out["mode"] == "stop" and out["dt_s"] == 0.01 and out["saturated_samples"] == 0
    (seg,) = out["segments"]
    assert {"from", "to", "start_s", "duration_s", "linear", "angular"} <= set(seg)
    assert (seg["from"], seg["to"], seg["start_s"]) == (0, 1, 0.0)
    assert set(seg["linear"]) == LINEAR_KEYS
    assert set(seg["angular"]) == ANGULAR_KEYS
    lin = seg["linear"]
    assert lin["case"] == "I"
    assert lin["t1_s"] == pytest.approx(1.143 / 0.65)
    assert lin["t3_s"] == pytest.approx(1.143 / 0.95)
    assert lin["peak_m_s"] == 1.143 and lin["distance_m"] == 3.0
    assert lin["waypoint_radius_m"] == pytest.approx(0.6876, abs=1e-4)
    assert seg["angular"]["case"] == "none"


def test_json_output_for_l_path_blend() -> None:
    res = run(str(EXAMPLES / "l_path_3x3.json"), "--json", "--mode", "blend")
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["mode"] == "blend"
    assert out["duration_s"] == pytest.approx(8.6766, abs=1e-4)
    assert [s["angular"]["case"] for s in out["segments"]] == ["none", "II", "none"]
    assert out["segments"][1]["angular"]["peak_deg_s"] == pytest.approx(73.13, abs=5e-3)


def test_csv_has_unit_headers_and_parses(tmp_path: Path) -> None:
    target = tmp_path / "plan.csv"
    res = run(str(EXAMPLES / "line_3m.json"), "--csv", str(target), "--dt-ms", "5")
    assert res.returncode == 0, res.stderr
    with target.open(newline="") as f:
        rows = list(csv.reader(f))
    header, body = rows[0], rows[1:]
    for col in header:
        # A unit suffix on every physical quantity; duty is a fraction, segment an index.
        assert (
            col.endswith(("_s", "_m", "_deg", "_m_s", "_deg_s"))
            or col.startswith("duty_")
            or col
            in {
                "segment",
                "saturated",
            }
        ), col
    assert {"t_s", "x_m", "y_m", "heading_deg", "vx_m_s", "vy_m_s", "wz_deg_s"} <= set(header)
    assert [c for c in header if c.startswith("duty_")] == [
        "duty_front",
        "duty_left",
        "duty_rear",
        "duty_right",
    ]
    table = [dict(zip(header, (float(v) for v in r), strict=True)) for r in body]
    # 0 … 4.105 s every 5 ms: 822 grid samples (0 … 4.105) plus the exact end 4.10548 s.
    assert len(table) == math.floor(4.105481632609689 / 0.005) + 2
    assert table[0]["t_s"] == 0.0 and table[-1]["t_s"] == pytest.approx(4.1055, abs=1e-4)
    assert table[-1]["x_m"] == 3.0 and table[-1]["vx_m_s"] == 0.0
    assert all(b["t_s"] > a["t_s"] for a, b in itertools.pairwise(table))
    assert max(abs(r["duty_left"]) for r in table) == pytest.approx(0.714375, abs=1e-6)


def test_human_table_by_default() -> None:
    res = run(str(EXAMPLES / "rotate_90.json"))
    assert res.returncode == 0, res.stderr
    assert "2.461 s" in res.stdout and "73.13" in res.stdout


def write(tmp: Path, name: str, text: str) -> str:
    p = tmp / name
    p.write_text(text, encoding="utf-8")
    return str(p)


TWO = '{"waypoints": [{"x_m": 0, "y_m": 0, "heading_deg": 0}, {"x_m": 1, "y_m": 0, "heading_deg": 0}]}'
PARAMS_ZERO = json.dumps(
    {
        "linear": {"max_speed_m_s": 1.143, "accel_m_s2": 0.0, "decel_m_s2": 0.95},
        "angular": {"max_speed_deg_s": 122.7, "accel_deg_s2": 43.82, "decel_deg_s2": 92.25},
    }
)


BAD_INPUTS: list[tuple[str, dict[str, str], list[str], str]] = [
    ("missing file", {}, ["{tmp}/nope.json"], "not found"),
    ("bad JSON", {"w.json": '{"waypoints": ['}, ["{tmp}/w.json"], "invalid JSON"),
    ("NaN", {"w.json": TWO.replace('"x_m": 1', '"x_m": NaN')}, ["{tmp}/w.json"], "NaN"),
    ("Infinity", {"w.json": TWO.replace('"x_m": 1', '"x_m": Infinity')}, ["{tmp}/w.json"], "Infinity"),
    ("inf by overflow", {"w.json": TWO.replace('"x_m": 1', '"x_m": 1e400')}, ["{tmp}/w.json"], "x_m"),
    # A 401-digit JSON integer parses to a Python int too large for a float.
    ("huge integer", {"w.json": TWO.replace('"x_m": 1', '"x_m": 1' + "0" * 400)}, ["{tmp}/w.json"], "x_m"),
    ("missing field", {"w.json": TWO.replace('"y_m": 0, ', "", 1)}, ["{tmp}/w.json"], "waypoints[0].y_m"),
    (
        "one waypoint",
        {"w.json": '{"waypoints": [{"x_m": 0, "y_m": 0, "heading_deg": 0}]}'},
        ["{tmp}/w.json"],
        "at least 2",
    ),
    (
        "non-positive limit",
        {"w.json": TWO, "p.json": PARAMS_ZERO},
        ["{tmp}/w.json", "--params", "{tmp}/p.json"],
        "linear.accel_m_s2",
    ),
    ("dt zero", {"w.json": TWO}, ["{tmp}/w.json", "--dt-ms", "0"], "--dt-ms"),
    ("dt not a number", {"w.json": TWO}, ["{tmp}/w.json", "--dt-ms", "abc"], "--dt-ms"),
    ("dt NaN", {"w.json": TWO}, ["{tmp}/w.json", "--dt-ms", "nan"], "--dt-ms"),
    ("dt too big", {"w.json": TWO}, ["{tmp}/w.json", "--dt-ms", "5000"], "--dt-ms"),
]


@pytest.fixture(scope="module")
def bad_input_results(
    tmp_path_factory: pytest.TempPathFactory,
) -> dict[str, subprocess.CompletedProcess[str]]:
    # Each case is its own process; start them together so the suite stays fast.
    jobs = {}
    for case, files, extra, _ in BAD_INPUTS:
        tmp = tmp_path_factory.mktemp("bad")
        for name, text in files.items():
            write(tmp, name, text)
        jobs[case] = [a.replace("{tmp}", str(tmp)) for a in extra]
    with ThreadPoolExecutor(max_workers=4) as pool:
        futures = {case: pool.submit(run, *args) for case, args in jobs.items()}
        return {case: f.result() for case, f in futures.items()}


@pytest.mark.parametrize(("case", "needle"), [(c, n) for c, _, _, n in BAD_INPUTS])
def test_bad_input_exits_2_with_one_line(
    bad_input_results: dict[str, subprocess.CompletedProcess[str]], case: str, needle: str
) -> None:
    res = bad_input_results[case]
    assert res.returncode == 2, (case, res.stdout, res.stderr)
    lines = res.stderr.splitlines()
    assert len(lines) == 1, (case, res.stderr)
    assert "Traceback" not in res.stderr
    assert needle in lines[0], (case, lines[0])
    assert res.stdout == ""
