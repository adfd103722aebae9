"""Fig. 5 of the paper: latent-term extraction on the friction robot.

LNN (4 x 96), PENN (4 x 96 plus friction 3 x 32, trained jointly) and TS-PENN (H 4 x 64,
g 4 x 32, f 3 x 32, g first on the static samples) learn robot-friction; each is then
evaluated over 50 s of controlled motion it was not trained on, against the
simulator's ground truth: mean absolute error of tau_m, H qdd, c, g and f, and the
joint-2 waveforms of g and f.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from penndyn import robots, sim
from penndyn._plotting import pyplot, save_png
from penndyn.control import compare_tracking
from penndyn.eval import evaluate, predictions
from penndyn.models import ModelConfig
from penndyn.progress import Progress, track
from penndyn.reproduce._common import Budget, training_data, write_outputs
from penndyn.train import TrainConfig, train

ROBOT = "robot-friction"
CONFIGS = {
    "LNN": ModelConfig("lnn", 3, (96, 96, 96, 96)),
    "PENN": ModelConfig("penn", 3, (96, 96, 96, 96), friction_hidden=(32, 32, 32)),
    "TS-PENN": ModelConfig("tspenn", 3, (64, 64, 64, 64), gravity_hidden=(32, 32, 32, 32),
                           friction_hidden=(32, 32, 32)),
}
#: TS-PENN as penndyn trains it: the paper's two steps, then a joint refinement.
REFINE_EPOCHS = 100
#: The entries: name -> (configuration, refinement epochs).
ENTRIES = {
    "LNN": ("LNN", 0),
    "PENN": ("PENN", 0),
    "TS-PENN (two steps)": ("TS-PENN", 0),
    "TS-PENN": ("TS-PENN", REFINE_EPOCHS),
}
TERMS = ("tau_m", "H_qdd", "c", "g", "f")
REDUCTION_TARGET = 95.0  # % below PENN for g and f
TAU_FACTOR = 2.0  # TS-PENN's tau_m MAE within twice PENN's


def evaluation_data(seconds: float, rate: float = 100.0, seed: int = 777):
    """``seconds`` of controlled motion on an unseen sinusoid reference."""
    robot = robots.load(ROBOT)
    ref = sim.random_trajectories(robot, 1, seconds, "sinusoid", seed=seed)
    return sim.simulate(robot, ref, seconds, rate, seed=seed)


def reproduce_fig5(out: Path, quick: bool = False, seed: int = 0, progress: bool | Progress = False,
                   threads: int = 2) -> dict[str, Any]:
    """Run the Fig. 5 reproduction; writes fig5.{md,csv,json} and fig5.png to ``out``."""
    # g is learnt from static samples alone, so it needs many distinct poses at rest:
    # 20 random-walk via-point trajectories give about 560.
    budget = Budget.quick() if quick else Budget.full(trajectories=40, static_poses=True)
    started = time.perf_counter()
    data = training_data(ROBOT, budget, seed)
    test = evaluation_data(budget.eval_seconds)
    config = TrainConfig(epochs=budget.epochs, static_epochs=budget.static_epochs, seed=seed,
                         min_static=10 if quick else 100, threads=threads)
    models, results = {}, {}
    for name, (config_name, refine) in track(ENTRIES.items(), progress, "fig5", "model"):
        refine = min(refine, budget.epochs)
        slug = name.lower().replace(" ", "-").replace("(", "").replace(")", "")
        result = train(data, CONFIGS[config_name], replace(config, refine_epochs=refine),
                       out=out / "models" / slug, alpha="scalar", force=True)
        models[name] = result.model
        results[name] = {**evaluate(result.model, test), "alpha": result.metrics["alpha"],
                         "train_seconds": result.metrics["train_seconds"],
                         "epochs_run": result.metrics["epochs_run"]}
    verdict = {name: _verdict(results["PENN"]["mae"], results[name]["mae"])
               for name in ("TS-PENN", "TS-PENN (two steps)")}
    # Fig. 1: each model as the controller's dynamics on an unseen reference.
    tracking = compare_tracking(robots.load(ROBOT), models, seconds=budget.eval_seconds)
    payload = {"quick": quick, "robot": ROBOT, "budget": budget.__dict__, "seed": seed,
               "evaluation_seconds": budget.eval_seconds, "results": results,
               "verdict": verdict, "tracking": tracking,
               "wall_seconds": time.perf_counter() - started}
    rows = [{"model": n, **{f"mae_{t}": r["mae"][t] for t in TERMS}, "alpha": r["alpha"]}
            for n, r in results.items()]
    write_outputs(out, "fig5", payload, rows, _markdown(results, verdict, tracking, quick))
    _plot(out / "fig5.png", models, test)
    return payload


def _verdict(penn: dict[str, float], ts: dict[str, float]) -> dict[str, Any]:
    reduction = {t: 100.0 * (1 - ts[t] / penn[t]) if penn[t] > 0 else 0.0 for t in ("g", "f")}
    return {
        "g_reduction_percent": reduction["g"],
        "f_reduction_percent": reduction["f"],
        "tau_m_ratio_ts_over_penn": ts["tau_m"] / penn["tau_m"],
        "meets_g_f": min(reduction.values()) >= REDUCTION_TARGET,
        "meets_tau_m": ts["tau_m"] <= TAU_FACTOR * penn["tau_m"],
    }


def _markdown(results, verdict, tracking, quick) -> str:
    lines = [
        "# Fig. 5: latent-term extraction on robot-friction" + (" (quick mode)" if quick else ""),
        "",
        "Mean absolute error (N m) over the evaluation motion, against the simulator's ground "
        "truth (f: the friction estimate against tau_f).",
        "",
        "| model | tau_m | H qdd | c | g | f |",
        "|---|---|---|---|---|---|",
    ]
    for name, r in results.items():
        lines.append(f"| {name} | " + " | ".join(f"{r['mae'][t]:.4f}" for t in TERMS) + " |")
    ok = lambda b: "meets" if b else "MISSES"  # noqa: E731
    lines.append("")
    for name, v in verdict.items():
        lines.append(
            f"{name} vs PENN: g MAE {v['g_reduction_percent']:.1f} % lower, f MAE "
            f"{v['f_reduction_percent']:.1f} % lower (target >= {REDUCTION_TARGET:g} %: "
            f"{ok(v['meets_g_f'])}); tau_m MAE ratio {v['tau_m_ratio_ts_over_penn']:.2f} "
            f"(target <= {TAU_FACTOR:g}: {ok(v['meets_tau_m'])})."
        )
    lines += [
        "",
        "TS-PENN (two steps) is the paper's procedure: g from the static samples, then H and f "
        f"with g frozen. TS-PENN (penndyn's default) adds {REFINE_EPOCHS} epochs in which all "
        "three networks are refined together at a lower learning rate, with step 1's loss on "
        "the static samples kept beside the torque loss. The paper reports about 99 % lower g "
        "and f errors.",
        "",
        "![Fig. 5](fig5.png)",
        "",
        f"## Closed-loop tracking (Fig. 1), {tracking['seconds']:g} s of an unseen reference",
        "",
        "| controller dynamics | tracking RMS error (rad) | one controller step (us) |",
        "|---|---|---|",
        *[f"| {k} | {v['tracking_rms_rad']:.4g} | {v['step_us']:.1f} |"
          for k, v in tracking["results"].items()],
        "",
        "The trained models are in models/ (`penndyn control models/ts-penn --robot "
        f"{ROBOT}`).",
        "",
    ]
    return "\n".join(lines)


def _plot(path: Path, models, test) -> None:
    """Joint 2's g and f against the ground truth, and each model's error in them."""
    plt = pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(14, 6.5), sharex=True)
    t = test.t
    j = 1  # joint 2
    truth = {"g": test.g[:, j], "f": test.tau_f[:, j]}
    labels = {"g": "gravity g", "f": "friction"}
    styles = {"LNN": (":", "C0"), "PENN": ("--", "C1"), "TS-PENN (two steps)": ("-.", "C2"),
              "TS-PENN": ("-", "C3")}
    for row, term in enumerate(("g", "f")):
        axes[row, 0].plot(t, truth[term], "k", lw=2, label="ground truth")
        for name, model in models.items():
            pred = predictions(model, test)[term][:, j]
            line, color = styles[name]
            axes[row, 0].plot(t, pred, line, color=color, lw=1.2, label=name)
            if name != "LNN":  # LNN has no friction model: its error is the whole of f
                axes[row, 1].plot(t, pred - truth[term], line, color=color, lw=1.2, label=name)
        axes[row, 0].set_ylabel(f"{labels[term]}, joint 2 (N m)")
        axes[row, 1].set_ylabel(f"error in {term}, joint 2 (N m)")
    for ax in axes.ravel():
        ax.grid(alpha=0.3)
        ax.legend(fontsize="small", ncol=3)
    for ax in axes[1]:
        ax.set_xlabel("t (s)")
    fig.suptitle("Fig. 5b, c: estimated gravity and friction of joint 2, and their errors")
    fig.tight_layout()
    save_png(fig, path)
