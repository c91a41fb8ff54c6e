"""Simulator benchmark and the atom preset's open-loop figures.

Prints (medians over ``--rounds``):
  * plant speed, in simulated seconds per second of this process's CPU time (the VM is
    shared and noisy: CPU time is steadier than wall time; run it on an idle machine and the
    two agree), driven the way the firmware emulator
    drives it: ``step`` every 1 ms, the duty of the paper's plans changing every 10 ms, the
    encoders read every 10 ms (target >= 1000x real time);
  * the same through the whole lockstep link (protocol bytes, emulator, camera);
  * the open-loop errors of the ``atom`` preset on the paper's three experiments, mean and
    standard deviation over ``--seeds`` seeds, next to the paper's §VII figures.
Run: ``.venv/bin/python bench/sim_bench.py``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

from drivers.sim.lockstep import LockstepLink, execute_open_loop
from drivers.sim.plant import SimulatedRobot
from drivers.sim.truth import TruthParams, truth_preset
from planner.geometry import preset
from planner.params import ATOM_GEN2
from planner.plan import Plan, plan_path
from planner.waypoints import waypoints_from_json

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
EXPERIMENTS = ("rotate_90", "line_3m", "l_path_3x3")
PAPER = {
    "rotate_90": "4° ± 1.2°",
    "line_3m": "12 cm ± 3 cm",
    "l_path_3x3": "4.5° ± 1.5°, 15 cm ± 6 cm (y)",
}


def load_plan(name: str) -> Plan:
    wps = waypoints_from_json(json.loads((EXAMPLES / f"{name}.json").read_text()))
    return plan_path(wps, ATOM_GEN2, preset("diamond-4"), 0.01)


def plant_speed(truth: TruthParams, plans: list[Plan], rounds: int) -> float:
    """Simulated seconds per wall second of the bare plant, emulator-style stepping."""
    programs = [[tuple(row) for row in p.duty.tolist()] for p in plans]
    results = []
    for _ in range(rounds):
        sim_s = 0.0
        t0 = time.process_time()
        for duty in programs:
            robot = SimulatedRobot(truth)
            last = len(duty) - 1
            for k in range(len(duty)):
                d = duty[min(k + 1, last)]
                for _ in range(10):
                    robot.step(d, 0.001)
                robot.encoder_counts()
            sim_s += robot.elapsed_s
        results.append(sim_s / (time.process_time() - t0))
    return statistics.median(results)


def lockstep_speed(truth: TruthParams, plans: list[Plan], rounds: int) -> float:
    results = []
    for _ in range(rounds):
        sim_s = 0.0
        t0 = time.process_time()
        for plan in plans:
            link = LockstepLink(truth)
            execute_open_loop(plan, link)
            sim_s += link.now_s
        results.append(sim_s / (time.process_time() - t0))
    return statistics.median(results)


def open_loop_figures(plans: dict[str, Plan], seeds: int) -> dict[str, dict[str, float]]:
    atom = truth_preset("atom")
    out: dict[str, dict[str, float]] = {}
    for name, plan in plans.items():
        runs = [execute_open_loop(plan, LockstepLink(atom, seed=s)) for s in range(seeds)]
        pos = [r.final_position_error_m for r in runs]
        head = [r.final_heading_error_deg for r in runs]
        out[name] = {
            "final_position_error_m_mean": statistics.mean(pos),
            "final_position_error_m_std": statistics.pstdev(pos),
            "final_heading_error_deg_mean": statistics.mean(head),
            "final_heading_error_deg_std": statistics.pstdev(head),
            "rms_position_error_m_mean": statistics.mean(r.rms_position_error_m for r in runs),
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args()
    plans = {name: load_plan(name) for name in EXPERIMENTS}
    result: dict[str, object] = {}
    for preset_name in ("ideal", "atom"):
        truth = truth_preset(preset_name)
        result[f"plant_x_realtime_{preset_name}"] = plant_speed(truth, list(plans.values()), args.rounds)
        result[f"lockstep_x_realtime_{preset_name}"] = lockstep_speed(
            truth, list(plans.values()), max(1, args.rounds // 2)
        )
    figures = open_loop_figures(plans, args.seeds)
    result["atom_open_loop"] = figures
    if args.json:
        print(json.dumps(result, indent=2))
        return
    for key in ("plant_x_realtime_ideal", "plant_x_realtime_atom"):
        print(f"{key:32s} {result[key]:8.0f}x real time (target >= 1000x)")
    for key in ("lockstep_x_realtime_ideal", "lockstep_x_realtime_atom"):
        print(f"{key:32s} {result[key]:8.0f}x real time (protocol + emulator + camera)")
    print(f"atom open loop, mean ± std over seeds 0..{args.seeds - 1} (camera-measured):")
    for name, f in figures.items():
        print(
            f"  {name:11s} position {f['final_position_error_m_mean'] * 100:5.1f} ± "
            f"{f['final_position_error_m_std'] * 100:4.1f} cm, heading "
            f"{f['final_heading_error_deg_mean']:6.2f} ± {f['final_heading_error_deg_std']:4.2f}°"
            f"   (paper: {PAPER[name]})"
        )


if __name__ == "__main__":
    main()
