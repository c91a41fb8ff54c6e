"""Simulator benchmark and the atom preset's open-loop figures.

Prints (medians over ``--rounds``):
  * plant speed, in simulated seconds per second of this process's CPU time (the VM is
    shared and noisy: CPU time is steadier than wall time; run it on an idle machine and the
    two agree), driven the way the firmware emulator
    drives it: ``step`` every 1 ms, the duty of the paper's plans changing every 10 ms, the
    encoders read every 10 ms (target >= 1000x real time);
  * the same through the whole lockstep link (protocol bytes, emulator, camera), target
    >= 1000x real time on the atom preset (issue 18), printed MET / NOT MET;
  * the wall time of ``omniball experiment all --repeat 20`` in a fresh process (start-up
    and storage included; a throw-away SQLite file), against 1.5 s, unless ``--no-cli``;
  * the open-loop errors of the ``atom`` preset on the paper's three experiments, mean and
    standard deviation over ``--seeds`` seeds, next to the paper's §VII figures;
  * the lockstep path's cost per 10 ms tick by layer (µs of CPU time, atom preset): each layer
    replayed alone on the calls and bytes a recorded run gave it (``sim_layers.py``); the
    rest (emulator and link event loops, run source, bookkeeping) is the whole path's per-tick
    cost less their sum.
Run: ``.venv/bin/python bench/sim_bench.py``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from omniball.drivers.sim.lockstep import LockstepLink
from omniball.drivers.sim.plant import SimulatedRobot
from omniball.drivers.sim.truth import TruthParams, truth_preset
from omniball.planner.geometry import preset
from omniball.planner.params import ATOM_GEN2
from omniball.planner.plan import Plan, plan_path
from omniball.planner.waypoints import waypoints_from_json
from omniball.server.lab.virtual_clock import execute_open_loop
from sim_layers import LAYERS, layer_costs_us

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
EXPERIMENTS = ("rotate_90", "line_3m", "l_path_3x3")
TARGET_LOCKSTEP_X = 1000.0
TARGET_EXPERIMENT_ALL_S = 1.5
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
    programs = [[tuple(row) for row in p.samples.duty.tolist()] for p in plans]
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


def experiment_all_wall_s() -> tuple[float, float, float]:
    """Wall time (s) of ``omniball experiment all --repeat 20`` in a new process, its CPU
    time (user + system, s: on a loaded machine the wall time also holds the waits for a
    core), and the wall time of ``python -c pass`` (the interpreter's own start-up) next to it."""
    exe = Path(sys.executable).with_name("omniball")
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    with tempfile.TemporaryDirectory() as tmp:
        db = os.path.join(tmp, "bench.db")
        t0 = time.perf_counter()
        subprocess.run(
            [str(exe), "experiment", "all", "--repeat", "20", "--db", db, "--json"],
            check=True, stdout=subprocess.DEVNULL,
        )  # fmt: skip
        wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "pass"], check=True)
    return wall, cpu, time.perf_counter() - t0


def _print_layers(us: dict[str, float]) -> None:
    """The per-layer cost per 10 ms tick, and the speed the layers alone would allow."""
    print("lockstep cost per 10 ms tick, atom, µs of CPU (each layer replayed alone, sim_layers.py):")
    print("  " + "  ".join(f"{k} {us[k]:.1f}" for k in LAYERS))
    layers = sum(us[k] for k in LAYERS)
    print(
        f"  layers {layers:.1f} + rest (event loops, output queue, bookkeeping) {us['rest']:.1f} = "
        f"whole {us['whole']:.1f}; the layers alone would run at {1e4 / layers:.0f}x real time, "
        f"{TARGET_LOCKSTEP_X:.0f}x needs {1e4 / TARGET_LOCKSTEP_X:.0f} µs a tick in all"
    )


def _met(ok: bool) -> str:
    return "MET" if ok else "NOT MET"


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
    ap.add_argument("--no-cli", action="store_true", help="skip the experiment-all CLI timing")
    ap.add_argument("--no-layers", action="store_true", help="skip the per-layer cost per tick")
    args = ap.parse_args()
    plans = {name: load_plan(name) for name in EXPERIMENTS}
    result: dict[str, object] = {}
    for preset_name in ("ideal", "atom"):
        truth = truth_preset(preset_name)
        result[f"plant_x_realtime_{preset_name}"] = plant_speed(truth, list(plans.values()), args.rounds)
        result[f"lockstep_x_realtime_{preset_name}"] = lockstep_speed(
            truth, list(plans.values()), max(1, args.rounds // 2)
        )
    if not args.no_cli:
        wall, cpu, startup = experiment_all_wall_s()
        result["experiment_all_repeat20_wall_s"], result["experiment_all_repeat20_cpu_s"] = wall, cpu
        result["python_startup_s"] = startup
    if not args.no_layers:
        result["lockstep_us_per_tick_atom"] = layer_costs_us(
            truth_preset("atom"), list(plans.values()), max(3, args.rounds)
        )
    figures = open_loop_figures(plans, args.seeds)
    result["atom_open_loop"] = figures
    if args.json:
        print(json.dumps(result, indent=2))
        return
    for key in ("plant_x_realtime_ideal", "plant_x_realtime_atom"):
        print(f"{key:32s} {result[key]:8.0f}x real time (target >= 1000x)")
    print(f"{'lockstep_x_realtime_ideal':32s} {result['lockstep_x_realtime_ideal']:8.0f}x real time")
    atom_x = float(result["lockstep_x_realtime_atom"])  # type: ignore[arg-type]
    print(
        f"{'lockstep_x_realtime_atom':32s} {atom_x:8.0f}x real time (protocol + emulator + camera; "
        f"target >= {TARGET_LOCKSTEP_X:.0f}x) {_met(atom_x >= TARGET_LOCKSTEP_X)}"
    )
    if "experiment_all_repeat20_wall_s" in result:
        wall = float(result["experiment_all_repeat20_wall_s"])  # type: ignore[arg-type]
        print(
            f"{'omniball experiment all -r 20':32s} {wall:8.2f} s wall, start-up included "
            f"({result['experiment_all_repeat20_cpu_s']:.2f} s CPU; python -c pass "
            f"{result['python_startup_s']:.2f} s; target <= {TARGET_EXPERIMENT_ALL_S} s) "
            f"{_met(wall <= TARGET_EXPERIMENT_ALL_S)}"
        )
    if "lockstep_us_per_tick_atom" in result:
        _print_layers(result["lockstep_us_per_tick_atom"])  # type: ignore[arg-type]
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
