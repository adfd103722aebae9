"""Per-joint torque error on arms that are not the paper's: the paper's scalar alpha
against penndyn's per-joint scaling (``--alpha scalar`` against ``--alpha per-joint``).

    python benchmarks/bench_arms.py [--arms ur5,robot-7dof] [--models penn,tspenn]
                                    [--epochs 300] [--quick] [--json FILE]

For each arm: 10 minutes of motion at 100 Hz (20 references of 30 s, via points with a
hold at rest every 2.5 s alternating with sums of sinusoids), viscous friction; training
with ``penndyn.train``'s defaults except the epochs; the error on 4 separately simulated
trajectories that no split saw (held-out motion). ``--limit RAD`` clips every joint's
range to +-RAD (the UR5's +-2 pi otherwise asks 20 trajectories to cover a 6-D torus).
Prints, per arm and model, the aggregate error, every joint's error (relative to that
joint's own torque), the worst joint, and the g and f errors (MAE as % of mean |g| and
mean |tau_f|). The issue's bar: aggregate <= 1 % and every joint <= 3 %.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import pinocchio as pin

from penndyn import robots, sim, train
from penndyn._io import atomic_write_text
from penndyn.eval import evaluate, predictions
from penndyn.models import ModelConfig

#: Viscous friction (N m s/rad) for arms whose model has none.
FRICTION = {"ur5": (1.0, 1.0, 0.5, 0.1, 0.1, 0.02), "panda": (0.6, 0.6, 0.5, 0.5, 0.2, 0.2, 0.1)}


def arm(name: str, limit: float) -> robots.Robot:
    robot = robots.load(name, FRICTION.get(name))
    if limit > 0:
        model = pin.Model(robot.model)
        model.lowerPositionLimit = np.maximum(model.lowerPositionLimit, -limit)
        model.upperPositionLimit = np.minimum(model.upperPositionLimit, limit)
        robot = robots.Robot(robot.name, model, robot.friction_coefficients, robot.description)
    return robot


def data_sets(robot, count: int, seconds: float, seed: int):
    refs = sim.random_trajectories(robot, count, seconds, "mixed", seed)
    held = sim.random_trajectories(robot, 4, seconds, "mixed", seed + 1000)
    return (sim.simulate(robot, refs, seconds, 100.0, seed=seed),
            sim.simulate(robot, held, seconds, 100.0, seed=seed + 1000))


def latent_percent(model, data) -> dict[str, float]:
    pred = predictions(model, data)
    out = {}
    for name, truth in (("g", data.g), ("f", data.tau_f)):
        scale = float(np.mean(np.abs(truth)))
        out[name] = (100.0 * float(np.mean(np.abs(pred[name] - truth))) / scale
                     if scale > 0 else float("nan"))
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--arms", default="ur5,robot-7dof")
    p.add_argument("--models", default="penn")
    p.add_argument("--scalings", default="scalar,per-joint")
    p.add_argument("--epochs", type=int, default=train.TrainConfig.epochs)
    p.add_argument("--limit", type=float, default=1.6, help="joint range +-RAD (0: the model's)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--quick", action="store_true", help="a tiny budget, for tests")
    p.add_argument("--json", metavar="FILE")
    args = p.parse_args()
    count, seconds, epochs = (4, 5.0, 3) if args.quick else (20, 30.0, args.epochs)
    rows = []
    for name in args.arms.split(","):
        robot = arm(name, args.limit)
        data, held = data_sets(robot, count, seconds, args.seed)
        for kind in args.models.split(","):
            for scaling in args.scalings.split(","):
                tc = train.TrainConfig(epochs=epochs, static_epochs=epochs,
                                       refine_epochs=min(train.TrainConfig.refine_epochs, epochs),
                                       threads=args.threads, seed=args.seed)
                start = time.perf_counter()
                result = train.train(data, ModelConfig(kind, robot.dof), tc, alpha=scaling)
                wall = time.perf_counter() - start
                e = evaluate(result.model, held)
                row = {"arm": name, "model": kind, "alpha": scaling,
                       "error_percent": e["torque_error_percent"],
                       "error_percent_per_joint": e["torque_error_percent_per_joint"],
                       "worst_joint": e["worst_joint"],
                       "latent_mae_percent": latent_percent(result.model, held),
                       "train_seconds": wall, "joint_scale": result.metrics["joint_scale"],
                       "meets_bar": bool(e["torque_error_percent"] <= 1.0
                                         and max(e["torque_error_percent_per_joint"]) <= 3.0)}
                rows.append(row)
                print(f"{name:<11} {kind:<7} {scaling:<7} error {row['error_percent']:6.2f} % | "
                      "per joint " + " ".join(f"{v:.2f}" for v in
                                              row["error_percent_per_joint"])
                      + f" | worst {row['worst_joint']} | g {row['latent_mae_percent']['g']:.2f}"
                      f" % f {row['latent_mae_percent']['f']:.2f} % | {wall:.0f} s"
                      + ("" if row["meets_bar"] else " | misses the bar"), flush=True)
    if args.json:
        atomic_write_text(args.json, json.dumps({"quick": args.quick, "epochs": epochs,
                                                 "limit_rad": args.limit, "rows": rows},
                                                indent=2) + "\n")


if __name__ == "__main__":
    main()
