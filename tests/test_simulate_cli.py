"""``omniball simulate`` and ``omniball sim-firmware`` end to end."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import serial
from omniball.drivers.protocol import (
    Ack,
    Command,
    CommandCode,
    ControllerState,
    FrameReader,
    Setpoint,
    Telemetry,
    encode,
)
from omniball.drivers.sim.truth import truth_preset
from omniball.server.cli import main

ROOT = Path(__file__).resolve().parent.parent
LINE = str(ROOT / "examples" / "line_3m.json")
KEYS = {
    "duration_s",
    "final_position_error_m",
    "final_heading_error_deg",
    "rms_position_error_m",
    "max_position_error_m",
}
OMNIBALL = [sys.executable, "-m", "omniball.server.cli"]


def run_json(capsys: pytest.CaptureFixture[str], *argv: str) -> dict[str, float]:
    assert main(["simulate", LINE, "--json", *argv]) == 0
    out = json.loads(capsys.readouterr().out)
    assert isinstance(out, dict)
    return out


def test_ideal_line_is_followed_to_the_millimetre(capsys: pytest.CaptureFixture[str]) -> None:
    out = run_json(capsys, "--preset", "ideal")
    assert set(out) == KEYS
    assert out["final_position_error_m"] < 1e-3
    assert out["rms_position_error_m"] < 1e-3
    assert out["max_position_error_m"] < 1e-3
    assert abs(out["final_heading_error_deg"]) < 0.05
    assert 4.0 < out["duration_s"] < 4.3  # 3 m at the paper's limits


def test_atom_line_misses_by_the_tuned_amount(capsys: pytest.CaptureFixture[str]) -> None:
    out = run_json(capsys, "--preset", "atom")
    assert set(out) == KEYS
    assert 0.07 < out["final_position_error_m"] < 0.20
    assert out["max_position_error_m"] >= out["rms_position_error_m"] > 0.02
    again = run_json(capsys)  # atom is the default, and seed 0 its seed: the same run
    assert again == out
    other = run_json(capsys, "--seed", "4")
    assert other["final_position_error_m"] != out["final_position_error_m"]


def test_truth_file_and_human_summary(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    truth = tmp_path / "truth.json"
    truth.write_text(json.dumps(truth_preset("ideal").to_json()))
    assert main(["simulate", LINE, "--truth", str(truth)]) == 0
    text = capsys.readouterr().out
    assert "final position" in text and "truth ideal" in text


def one_line_error(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    assert main(argv) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert "Traceback" not in captured.err
    return lines[0]


def test_bad_input_is_one_line_and_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert "file not found" in one_line_error(["simulate", str(tmp_path / "nope.json")], capsys)
    broken = tmp_path / "broken.json"
    broken.write_text("{not json")
    assert "--truth" in one_line_error(["simulate", LINE, "--truth", str(broken)], capsys)
    bad = tmp_path / "bad.json"
    data = truth_preset("atom").to_json()
    data["limits"]["angular"]["decel_deg_s2"] = 0
    bad.write_text(json.dumps(data))
    err = one_line_error(["simulate", LINE, "--truth", str(bad)], capsys)
    assert "truth.limits.angular.decel_deg_s2" in err
    assert "--preset" in one_line_error(["simulate", LINE, "--preset", "perfect"], capsys)
    both = ["simulate", LINE, "--preset", "atom", "--truth", str(bad)]
    assert "not allowed with" in one_line_error(both, capsys)
    assert "--dt-ms" in one_line_error(["simulate", LINE, "--dt-ms", "500"], capsys)
    assert "--geometry" in one_line_error(["simulate", LINE, "--geometry", "triangle-3"], capsys)
    assert "--seed" in one_line_error(["simulate", LINE, "--seed", "-1"], capsys)
    bad_params = tmp_path / "params.json"
    bad_params.write_text('{"linear": {}, "angular": {}}')
    assert "linear.max_speed_m_s" in one_line_error(["simulate", LINE, "--params", str(bad_params)], capsys)


def test_bad_input_from_the_real_process_has_no_traceback(tmp_path: Path) -> None:
    proc = subprocess.run(
        [*OMNIBALL, "simulate", str(tmp_path / "missing.json"), "--json"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )
    assert proc.returncode == 2
    assert proc.stdout == ""
    assert len(proc.stderr.strip().splitlines()) == 1
    assert "Traceback" not in proc.stderr


def test_sim_firmware_serves_a_moving_robot_on_a_pty_until_ctrl_c(tmp_path: Path) -> None:
    link = tmp_path / "robot"
    proc = subprocess.Popen(
        [*OMNIBALL, "sim-firmware", "--preset", "ideal", "--baud", "1000000", "--link", str(link)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == str(link)
        port = serial.Serial(str(link), 1_000_000, timeout=0.02)
        reader = FrameReader()
        port.write(encode(Command(1, CommandCode.HELLO)) + encode(Command(2, CommandCode.ARM)))
        acks: list[Ack] = []
        last: Telemetry | None = None
        seq = 0
        deadline = time.monotonic() + 1.5
        while time.monotonic() < deadline:
            seq += 1
            port.write(encode(Setpoint(seq, True, (0, -8000, 0, 8000))))  # forward, ~0.39 m/s
            for msg in reader.feed(port.read(4096)):
                if isinstance(msg, Ack):
                    acks.append(msg)
                elif isinstance(msg, Telemetry):
                    last = msg
        port.close()
        assert [a.code for a in acks] == [CommandCode.HELLO, CommandCode.ARM]
        assert acks[0].motor_count == 4
        assert last is not None and last.state is ControllerState.ARMED
        # Right ball forward, left backward, by the same amount: the robot drove straight.
        assert last.encoders[3] > 1000
        assert last.encoders[1] == pytest.approx(-last.encoders[3], abs=2)
        assert last.encoders[0] == last.encoders[2] == 0
    finally:
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=10)
    assert proc.returncode == 0
    assert "Traceback" not in err
    assert not os.path.lexists(link)


def test_sim_firmware_bad_truth_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "t.json"
    bad.write_text("[]")
    assert "truth" in one_line_error(["sim-firmware", "--truth", str(bad)], capsys)
    assert "--baud" in one_line_error(["sim-firmware", "--baud", "12"], capsys)
