"""Simulation speed: simulated seconds per wall second at 1 kHz labels.

    python benchmarks/bench_sim.py [--repeats 5] [--json FILE]

Runs on one core (affinity set where the OS allows). For each robot it times a 50 s
trajectory (sinusoids and via points, interleaved) and prints the median; it also
compares integrating 8 trajectories one at a time against together (Pinocchio's
batched RNEA/ABA), interleaved in the same run. The target: 50 s of robot-a in under
1 s of wall time.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

from penndyn import robots, sim
from penndyn._io import atomic_write_text


def timed(robot, refs, seconds, batch=8):
    start = time.perf_counter()
    sim.simulate(robot, refs, seconds, rate=1000.0, batch=batch)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seconds", type=float, default=50.0)
    parser.add_argument("--robots", default="robot-a,robot-friction,robot-7dof")
    parser.add_argument("--json", metavar="FILE")
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    results = {"seconds": args.seconds, "rate_hz": 1000.0, "repeats": args.repeats, "robots": {}}
    print(f"{'robot':<15} {'dof':>3} {'kind':<9} {'median wall s':>13} {'sim s / wall s':>15}")
    for name in args.robots.split(","):
        robot = robots.load(name)
        kinds = {k: sim.random_trajectories(robot, 1, args.seconds, k, seed=1)
                 for k in ("sinusoid", "via")}
        walls = {k: [] for k in kinds}
        for _ in range(args.repeats):
            for k, refs in kinds.items():  # interleaved
                walls[k].append(timed(robot, refs, args.seconds))
        entry = {}
        for k, w in walls.items():
            med = statistics.median(w)
            entry[k] = {"median_wall_s": med, "sim_s_per_wall_s": args.seconds / med, "all": w}
            print(f"{name:<15} {robot.dof:>3} {k:<9} {med:>13.3f} {args.seconds / med:>15.1f}")
        results["robots"][name] = entry
    robot = robots.load("robot-a")
    refs = sim.random_trajectories(robot, 8, 10.0, "mixed", seed=2)
    one, together = [], []
    for _ in range(args.repeats):
        one.append(timed(robot, refs, 10.0, batch=1))
        together.append(timed(robot, refs, 10.0, batch=8))
    ratio = statistics.median(one) / statistics.median(together)
    print(f"robot-a, 8 x 10 s: one at a time {statistics.median(one):.3f} s, batched "
          f"{statistics.median(together):.3f} s, speed-up {ratio:.2f}x")
    results["batched_8x10s"] = {"one_at_a_time_s": one, "batched_s": together, "speedup": ratio}
    a = results["robots"].get("robot-a")
    if a:
        worst = max(v["median_wall_s"] for v in a.values())
        verdict = "meets" if worst < 1.0 else "MISSES"
        print(f"target: {args.seconds:g} s of robot-a in < 1 s wall: {worst:.3f} s ({verdict})")
        results["robot_a_target_met"] = worst < 1.0
    if args.json:
        atomic_write_text(args.json, json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
