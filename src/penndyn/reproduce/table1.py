"""Table I and Fig. 3 of the paper: torque error without and with torque scaling.

For each of robot-a ... robot-g: the prior LNN (alpha = 1) gives ``Error``; the PENN
with the data-chosen alpha gives ``Error_alpha (auto)``; a sweep of PENN over the
paper's alpha candidates gives the best alpha and ``Error_alpha (best)``. Errors are
100 ||tau_hat - tau_m|| / ||tau_m|| on the test trajectories (never trained on).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from penndyn import robots
from penndyn._plotting import pyplot, save_png
from penndyn.errors import PenndynError
from penndyn.eval import predictions
from penndyn.models import ModelConfig
from penndyn.progress import Progress, Task
from penndyn.reproduce._common import Budget, training_data, write_outputs
from penndyn.train import TrainConfig, split_for_training, train

ALPHA_CANDIDATES = (0.1, 1.0, 10.0, 100.0, 400.0, 1000.0, 10000.0)
PAPER_ERROR = {"robot-a": 96.3, "robot-g": 0.37}
PAPER_ERROR_ALPHA = (0.55, 0.79)
TARGET = 0.8
AIM = 0.5
FIG3_ALPHAS = (1.0, 10.0, 1000.0)


#: The PENN of Table I: the paper's friction network (the arms have no friction).
PENN_CONFIG = ModelConfig("penn", 3, friction_hidden=(32, 32, 32))


def reproduce_table1(
    out: Path, quick: bool = False, robot_names: list[str] | None = None,
    alphas: tuple[float, ...] = ALPHA_CANDIDATES, seed: int = 0, progress: bool | Progress = False,
    threads: int = 2,
) -> dict[str, Any]:
    """Run the Table I reproduction, write table1.{md,csv,json} and fig3.png to ``out``."""
    budget = Budget.quick() if quick else Budget.full()
    names = list(robot_names or robots.TABLE1_MAGNITUDES)
    for name in names:
        if name not in robots.TABLE1_MAGNITUDES:
            raise PenndynError(f"robot {name!r} is not one of Table I's robot-a..robot-g")
    config = TrainConfig(epochs=budget.epochs, seed=seed, threads=threads)
    rows, fig3_models, started = [], {}, time.perf_counter()
    jobs = len(names) * (2 + len(alphas))
    with Task(progress, "table1", jobs, "model") as task:
        for name in names:
            data = training_data(name, budget, seed)
            magnitude = robots.magnitudes(robots.load(name)).mass_matrix
            lnn = train(data, ModelConfig("lnn", 3), config, alpha=1.0)
            task.step(task.done + 1)
            auto = train(data, PENN_CONFIG, config, alpha="scalar")
            task.step(task.done + 1)
            sweep = {}
            for alpha in alphas:
                result = train(data, PENN_CONFIG, config, alpha=alpha)
                sweep[alpha] = result.metrics["test_error_percent"]
                if name == "robot-a" and alpha in FIG3_ALPHAS:  # Fig. 3 uses these
                    fig3_models[alpha] = result.model
                task.step(task.done + 1)
            best_alpha = min(sweep, key=sweep.get)
            rows.append({
                "robot": name,
                "magnitude": magnitude,
                "table1_magnitude": robots.TABLE1_MAGNITUDES.get(name),
                "error_percent": lnn.metrics["test_error_percent"],
                "alpha_auto": auto.metrics["alpha"],
                "error_alpha_auto_percent": auto.metrics["test_error_percent"],
                "alpha_best": best_alpha,
                "error_alpha_best_percent": sweep[best_alpha],
                "sweep": {str(a): e for a, e in sweep.items()},
            })
            if fig3_models and name == "robot-a":
                _fig3(out / "fig3.png", fig3_models, split_for_training(data, config)[2])
            payload = _payload(rows, budget, seed, quick, alphas, started, len(names))
            # Written after every robot, so that a long run shows its progress and a kill
            # loses at most the robot in hand.
            flat = [{k: v for k, v in r.items() if k != "sweep"} for r in rows]
            write_outputs(out, "table1", payload, flat,
                          _markdown(rows, payload["verdict"], quick, alphas))
    return payload


def _payload(rows, budget, seed, quick, alphas, started, total) -> dict[str, Any]:
    worst_auto = max(r["error_alpha_auto_percent"] for r in rows)
    worst_best = max(r["error_alpha_best_percent"] for r in rows)
    verdict = {
        "robots_done": len(rows),
        "robots_total": total,
        "target_percent": TARGET,
        "aim_percent": AIM,
        "auto_meets_target": worst_auto <= TARGET,
        "best_meets_target": worst_best <= TARGET,
        "auto_meets_aim": worst_auto <= AIM,
        "worst_error_alpha_auto_percent": worst_auto,
        "worst_error_alpha_best_percent": worst_best,
    }
    return {"quick": quick, "budget": budget.__dict__, "seed": seed, "alphas": list(alphas),
            "rows": rows, "verdict": verdict,
            "paper": {"error_percent": PAPER_ERROR, "error_alpha_range_percent": PAPER_ERROR_ALPHA},
            "wall_seconds": time.perf_counter() - started}


def _markdown(rows, verdict, quick, alphas) -> str:
    lines = [
        "# Table I: torque error without and with scaling" + (" (quick mode)" if quick else ""),
        "",
        "Error = 100 ||tau_hat - tau_m|| / ||tau_m|| on the test trajectories. Error: the prior "
        "LNN, alpha = 1. Error_alpha: PENN with the data-chosen alpha (auto) and with the best "
        f"alpha of the sweep {list(alphas)}.",
        "",
        "| robot | magnitude (mean abs H) | Error % | alpha auto | Error_alpha auto % "
        "| alpha best | Error_alpha best % |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['robot']} | {r['magnitude']:.3g} | {r['error_percent']:.2f} | "
            f"{r['alpha_auto']:g} | {r['error_alpha_auto_percent']:.3f} | {r['alpha_best']:g} | "
            f"{r['error_alpha_best_percent']:.3f} |"
        )
    status = lambda ok: "meets" if ok else "MISSES"  # noqa: E731
    lines += [
        "",
        f"Robots done: {verdict['robots_done']} of {verdict['robots_total']}. "
        f"Target Error_alpha <= {TARGET} % on every robot: auto alpha "
        f"{status(verdict['auto_meets_target'])} (worst "
        f"{verdict['worst_error_alpha_auto_percent']:.3f} %), best alpha "
        f"{status(verdict['best_meets_target'])} (worst "
        f"{verdict['worst_error_alpha_best_percent']:.3f} %). Aim < {AIM} %: auto "
        f"{status(verdict['auto_meets_aim'])}.",
        f"The paper: Error from {PAPER_ERROR['robot-a']} % (robot-a) down to "
        f"{PAPER_ERROR['robot-g']} %, Error_alpha {PAPER_ERROR_ALPHA[0]} % to "
        f"{PAPER_ERROR_ALPHA[1]} %.",
        "",
        "![Fig. 3](fig3.png)",
        "",
    ]
    return "\n".join(lines)


def _fig3(path: Path, models: dict[float, Any], test) -> None:
    plt = pyplot()
    first = test.trajectory == test.trajectory_ids[0]
    t = test.t[first] - test.t[first][0]
    fig, axes = plt.subplots(3, len(models), figsize=(4.2 * len(models), 7), sharex=True,
                             squeeze=False)
    for col, (alpha, model) in enumerate(sorted(models.items())):
        pred = predictions(model, test.select(first))["tau_m"]
        err = 100 * np.linalg.norm(pred - test.tau_m[first]) / np.linalg.norm(test.tau_m[first])
        for j in range(3):
            ax = axes[j, col]
            ax.plot(t, test.tau_m[first][:, j], "k", lw=1.2, label="true")
            ax.plot(t, pred[:, j], "r--", lw=1, label="estimated")
            ax.grid(alpha=0.3)
            if col == 0:
                ax.set_ylabel(f"tau_{j + 1} (N m)")
        axes[0, col].set_title(f"alpha = {alpha:g}: error {err:.2f} %")
        axes[-1, col].set_xlabel("t (s)")
    axes[0, 0].legend(fontsize="small")
    fig.suptitle("Fig. 3: robot-a, estimated vs true torque on a test trajectory")
    fig.tight_layout()
    save_png(fig, path)
