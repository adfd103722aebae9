"""A benchmark of real arms: TS-PENN, PENN, a black-box MLP and least squares, per joint.

``penndyn reproduce arms``: for each arm, 10 minutes of controlled motion at 100 Hz
(20 references of 30 s: via points with a hold at rest every 2.5 s, alternating with
sums of sinusoids), trained with ``penndyn train``'s defaults given the arm's URDF
(``--robot``: the chain mass model, ``mass_model="chain"``; ``"network"`` for the paper's
networks, which do not use the kinematics); scored on 4 references
of 30 s simulated separately (held-out motion that no split saw). Arms:

* ``robot-light``: robot-a scaled down (0.8 in length, 0.51 in mass), viscous friction;
* ``robot-coulomb``: robot-friction with Coulomb and Stribeck friction (a preset);
* ``robot-7dof``, ``panda``, ``ur5``: with viscous friction and Coulomb friction of
  ``COULOMB_FRACTION`` of each joint's peak torque, measured on a pilot run, Stribeck
  half as large again, smoothed over ``COULOMB_VELOCITY``. The UR5's joints are
  limited to +-``UR5_LIMIT`` rad (its +-2 pi asks 20 references to cover a 6-D torus).

Each method's torque error overall and per joint (each joint's relative to its own
torque), and on the samples where every joint slides (|qd| >= ``SLIDING_SPEED``); the
g and f errors as MAE in % of mean |g| and of mean |tau_f| (f on sliding samples);
training time. Every fit is journaled (``arms.jsonl``): a killed run resumes with the
fits it finished. Two extrapolation splits ask what the physics buys: ``speed`` trains
on the slower 70 % of the samples and tests on held-out samples faster than any of
them; ``workspace`` trains where joint 2 is below its 70th percentile and tests above.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from penndyn import robots, sim, train
from penndyn._io import append_json_line, read_json_lines
from penndyn._plotting import pyplot, save_png
from penndyn.data import Dataset
from penndyn.errors import PenndynError
from penndyn.eval import predictions
from penndyn.metrics import torque_error_percent
from penndyn.models import MASS_MODELS, ModelConfig
from penndyn.progress import Progress, Task
from penndyn.reproduce._common import write_outputs
from penndyn.robots import JointFriction, Robot

ARMS = ("robot-light", "robot-coulomb", "robot-7dof", "panda", "ur5")
METHODS = ("tspenn", "penn", "mlp", "least-squares")
SPLITS = ("speed", "workspace")
#: Viscous friction (N m s/rad) of the real arms, whose models have none.
VISCOUS = {"ur5": (1.0, 1.0, 0.5, 0.1, 0.1, 0.02), "panda": (0.6, 0.6, 0.5, 0.5, 0.2, 0.2, 0.1)}
COULOMB_FRACTION = 0.03
COULOMB_VELOCITY = 0.005  # rad/s
STRIBECK_VELOCITY = 0.1  # rad/s
UR5_LIMIT = 1.6  # rad
SLIDING_SPEED = 0.05  # rad/s
#: The issue's bars: (aggregate, worst joint) in %, without and with Coulomb friction
#: (with: on sliding samples; and <= ALL_SAMPLES_BAR over all samples), g and f MAE %.
BAR_VISCOUS = (1.0, 3.0)
BAR_COULOMB = (2.0, 5.0)
ALL_SAMPLES_BAR = 5.0
G_BAR, F_BAR = 5.0, 10.0


@dataclass(frozen=True)
class ArmBudget:
    trajectories: int = 20
    seconds: float = 30.0
    rate: float = 100.0
    held_out: int = 4
    epochs: int = train.TrainConfig.epochs

    @staticmethod
    def quick() -> ArmBudget:
        return ArmBudget(trajectories=4, seconds=6.0, rate=50.0, held_out=1, epochs=2)


def _light_arm() -> Robot:
    s = 0.8
    return robots.serial_arm(
        "robot-light", [s * 0.1] * 3, [s**3 * m for m in (0.175, 0.15, 0.125)], s * 0.025,
        friction=0.002, description="robot-a scaled by 0.8 in length, 0.51 in mass")


def _limited(robot: Robot, limit: float) -> Robot:
    model = pin.Model(robot.model)
    model.lowerPositionLimit = np.maximum(model.lowerPositionLimit, -limit)
    model.upperPositionLimit = np.minimum(model.upperPositionLimit, limit)
    return Robot(robot.name, model, robot.friction_law, robot.description)


def arm(name: str, budget: ArmBudget, seed: int = 0) -> Robot:
    """The benchmark's version of an arm, with its friction law."""
    if name == "robot-light":
        return _light_arm()
    if name == "robot-coulomb":
        return robots.load(name)
    if name not in ARMS:
        raise PenndynError(f"unknown arm {name!r}; the benchmark has {', '.join(ARMS)}")
    robot = robots.load(name, VISCOUS.get(name))
    if name == "ur5":
        robot = _limited(robot, UR5_LIMIT)
    pilot = sim.simulate(robot, sim.random_trajectories(robot, 2, budget.seconds, "mixed",
                                                        seed + 500),
                         budget.seconds, budget.rate)
    peak = np.max(np.abs(pilot.tau_m), axis=0)
    law = JointFriction.make(robot.dof, viscous=robot.friction_coefficients,
                             coulomb=COULOMB_FRACTION * peak,
                             stribeck=0.5 * COULOMB_FRACTION * peak,
                             coulomb_velocity=COULOMB_VELOCITY,
                             stribeck_velocity=STRIBECK_VELOCITY)
    return robot.with_friction(law)


#: How the chain's L-BFGS phases start (journaled, so that rows of an older start are
#: refitted): ``least-squares`` (the consistent projection of the least-squares fit, and
#: TS-PENN's step 3 anchored to the static samples) or ``polished`` (the fit's null
#: directions used to reach consistency, L-BFGS on the normal equations, no anchor).
CHAIN_START = "polished"


def _row_settings(settings: dict[str, Any], method: str | None) -> dict[str, Any]:
    """The settings a fit of ``method`` depends on: TS-PENN's own scaling threshold only
    for TS-PENN, the mass model and the physical parameters' learning rate only for the
    PENNs (and the torque loss's joint weighting), the chain's optimizer only for the
    chain (a journal from before these settings existed keeps the rows they leave)."""
    auto = dict(settings.get("auto_scaling") or {})
    if method != "tspenn":
        auto.pop("spread_tspenn", None)
    out = {**settings, "auto_scaling": auto}
    if method not in ("tspenn", "penn"):
        out.pop("mass_model", None)
        out.pop("joint_weighting", None)
        out.pop("physical_lr_gain", None)
        out.pop("chain_optimizer", None)
        out.pop("chain_start", None)
        return out
    if "mass_model" not in out:  # written before the chain: the networks, gain 1
        out.update(mass_model="network", physical_lr_gain=1.0)
    out.setdefault("joint_weighting", "none")  # written before the loss's joint weights
    if out["mass_model"] != "chain":  # the networks train by Adam whatever it says
        out.pop("chain_optimizer", None)
        out.pop("chain_start", None)
    else:
        if "chain_optimizer" not in out:  # written before L-BFGS: Adam
            out["chain_optimizer"] = "adam"
        out.setdefault("chain_start", "least-squares")  # written before the polish
    return out


def _speed(data: Dataset, scale: np.ndarray) -> np.ndarray:
    return np.sqrt(np.mean((data.qd / scale) ** 2, axis=1))


def extrapolation(split: str, data: Dataset, held: Dataset) -> tuple[Dataset, Dataset]:
    """(training data, test data) of an extrapolation split (see the module docstring)."""
    if split == "speed":
        scale = np.std(data.qd, axis=0) + 1e-12
        cut = np.quantile(_speed(data, scale), 0.7)
        return data.select(_speed(data, scale) <= cut), held.select(_speed(held, scale) > cut)
    joint = 1 if data.dof > 1 else 0
    cut = np.quantile(data.q[:, joint], 0.7)
    return data.select(data.q[:, joint] <= cut), held.select(held.q[:, joint] > cut)


def _fit(method: str, robot: Robot, data: Dataset, config: train.TrainConfig,
         friction_head: str | None, mass_model: str = "chain"):
    """A fitted model with ``latents`` or a LagrangianModel, and its wall time (s)."""
    started = time.perf_counter()
    if method in ("tspenn", "penn"):
        mc = ModelConfig(method, robot.dof, friction_head=friction_head)
        if mass_model == "chain":
            mc = train.chain_config(mc, robot)
        model = train.train(data, mc, config).model
    elif method == "mlp":
        tr, val, _ = train.split_for_training(data, config)
        model = train.train_mlp(tr, val, train.mlp_hidden_like(ModelConfig("penn", robot.dof)),
                                epochs=config.epochs, seed=config.seed, threads=config.threads)
    else:
        tr, _, _ = train.split_for_training(data, config)
        model = train.fit_least_squares(robot, tr, seed=config.seed)
    return model, time.perf_counter() - started


def _predict(model, data: Dataset) -> dict[str, np.ndarray]:
    if hasattr(model, "config"):  # a LagrangianModel
        p = predictions(model, data)
        return {"total": p["tau_m"], "gravity": p["g"], "friction": p["f"]}
    return model.latents(data.q, data.qd, data.qdd)


def score(model, data: Dataset) -> dict[str, Any]:
    """Errors on ``data``: all samples, sliding samples, per joint; g and f MAE %."""
    p = _predict(model, data)
    sliding = np.all(np.abs(data.qd) >= SLIDING_SPEED, axis=1)

    def errors(mask) -> dict[str, Any]:
        tau, est = data.tau_m[mask], p["total"][mask]
        if len(tau) == 0:
            return {"samples": 0, "error_percent": None, "per_joint": None}
        return {"samples": int(len(tau)), "error_percent": torque_error_percent(est, tau),
                "per_joint": [torque_error_percent(est[:, j], tau[:, j])
                              for j in range(data.dof)]}

    out = {"all": errors(slice(None)), "sliding": errors(sliding)}
    g, f = p["gravity"], p["friction"]
    out["g_mae_percent"] = (None if np.isnan(g).any() else
                            100 * float(np.mean(np.abs(g - data.g)) / np.mean(np.abs(data.g))))
    fmask = sliding if sliding.any() else slice(None)
    out["f_mae_percent"] = (None if np.isnan(f).any() else 100 * float(
        np.mean(np.abs(f[fmask] - data.tau_f[fmask])) / np.mean(np.abs(data.tau_f[fmask]))))
    return out


def _verdict(row: dict[str, Any], coulomb: bool) -> dict[str, bool]:
    agg, joint = BAR_COULOMB if coulomb else BAR_VISCOUS
    s = row["held_out"]["sliding" if coulomb else "all"]
    out = {"torque": (s["error_percent"] is not None and s["error_percent"] <= agg
                      and max(s["per_joint"]) <= joint)}
    if coulomb:
        out["all_samples"] = row["held_out"]["all"]["error_percent"] <= ALL_SAMPLES_BAR
    if row["method"] == "tspenn":
        g, f = row["held_out"]["g_mae_percent"], row["held_out"]["f_mae_percent"]
        out["g"] = g is not None and g <= G_BAR
        out["f"] = f is not None and f <= F_BAR
    return out


def reproduce_arms(out: Path, quick: bool = False, arms=ARMS, methods=METHODS,
                   splits=SPLITS, seed: int = 0, threads: int = 2,
                   friction_head: str | None = None, mass_model: str = "chain",
                   progress: bool | Progress = False, report_only: bool = False) -> dict[str, Any]:
    """Run the benchmark; writes arms.{md,csv,json} and arms.png to ``out``.

    ``report_only``: fit nothing; the report of every fit in ``out``'s journal with these
    settings (runs of different subsets into one folder add up)."""
    for name in arms:
        if name not in ARMS:
            raise PenndynError(f"unknown arm {name!r}; the benchmark has {', '.join(ARMS)}")
    for m in methods:
        if m not in METHODS:
            raise PenndynError(f"unknown method {m!r}; use {', '.join(METHODS)}")
    if mass_model not in MASS_MODELS:
        raise PenndynError(f"unknown mass model {mass_model!r}; use {', '.join(MASS_MODELS)}")
    for s in splits:
        if s not in SPLITS:
            raise PenndynError(f"unknown split {s!r}; use {', '.join(SPLITS)}")
    budget = ArmBudget.quick() if quick else ArmBudget()
    settings = {"quick": quick, "budget": budget.__dict__, "seed": seed,
                "friction_head": friction_head, "threads": threads, "mass_model": mass_model,
                "physical_lr_gain": train.TrainConfig.physical_lr_gain,
                "chain_optimizer": train.TrainConfig.chain_optimizer,
                "chain_start": CHAIN_START,
                # what the default weighting is for this mass model (auto: none for the chain)
                "joint_weighting": train.effective_joint_weighting(train.TrainConfig(),
                                                                   mass_model),
                "auto_scaling": {"spread": train.AUTO_SPREAD,
                                 "spread_tspenn": train.AUTO_SPREAD_TSPENN,
                                 "exponent": train.AUTO_JOINT_SCALE_EXPONENT}}
    out.mkdir(parents=True, exist_ok=True)
    journal = out / "arms.jsonl"
    done: dict[tuple[str, str, str], dict[str, Any]] = {}
    for record in read_json_lines(journal)[0]:  # a killed run resumes where it stopped
        row = record.get("row")
        if isinstance(row, dict) and isinstance(record.get("settings"), dict) and \
                _row_settings(record["settings"], row.get("method")) == \
                _row_settings(settings, row.get("method")):
            done[(row["arm"], row["method"], row["split"])] = row
    config = train.TrainConfig(epochs=budget.epochs, static_epochs=budget.epochs,
                               refine_epochs=min(train.TrainConfig.refine_epochs, budget.epochs),
                               threads=threads, seed=seed, min_static=10 if quick else 100)
    started = time.perf_counter()
    rows: list[dict[str, Any]] = []
    laws: dict[str, Any] = {}
    jobs = [(a, m, s) for a in arms for s in ("held-out", *splits) for m in methods
            if s == "held-out" or m != "tspenn"]
    if report_only:
        order = {name: i for i, name in enumerate(ARMS)}
        split_order = {s: i for i, s in enumerate(("held-out", *SPLITS))}
        method_order = {m: i for i, m in enumerate(METHODS)}
        rows = sorted(done.values(), key=lambda r: (order[r["arm"]], split_order[r["split"]],
                                                     method_order[r["method"]]))
        if not rows:
            raise PenndynError(f"{journal} holds no fits with these settings")
        arms = tuple(dict.fromkeys(r["arm"] for r in rows))
        methods = tuple(dict.fromkeys(r["method"] for r in rows))
        jobs = []
    with Task(progress, "arms", len(jobs), "fit") as task:
        for name in arms:
            robot = arm(name, budget, seed)
            if report_only:
                laws[name] = {"dof": robot.dof, "coulomb": not robot.friction_law.is_viscous,
                              "friction_law": robot.friction_law.to_dict(),
                              "description": robot.friction_law.describe()}
                continue
            refs = sim.random_trajectories(robot, budget.trajectories, budget.seconds, "mixed",
                                           seed)
            data = sim.simulate(robot, refs, budget.seconds, budget.rate, seed=seed)
            held_refs = sim.random_trajectories(robot, budget.held_out, budget.seconds,
                                                "mixed", seed + 1000)
            held = sim.simulate(robot, held_refs, budget.seconds, budget.rate, seed=seed + 1000)
            coulomb = not robot.friction_law.is_viscous
            laws[name] = {"dof": robot.dof, "coulomb": coulomb,
                          "friction_law": robot.friction_law.to_dict(),
                          "description": robot.friction_law.describe()}
            for split in ("held-out", *splits):
                train_data, test = ((data, held) if split == "held-out"
                                    else extrapolation(split, data, held))
                for method in methods:
                    if method == "tspenn" and split != "held-out":
                        continue  # extrapolation compares the physics with the black box
                    row = done.get((name, method, split))
                    if row is None:
                        model, wall = _fit(method, robot, train_data, config, friction_head,
                                           mass_model)
                        row = {"arm": name, "dof": robot.dof, "coulomb": coulomb,
                               "method": method, "split": split, "train_seconds": wall,
                               "held_out": score(model, test)}
                        if split == "held-out":
                            row["meets"] = _verdict(row, coulomb)
                        append_json_line(journal, {"settings": settings, "row": row})
                    rows.append(row)
                    task.step(task.done + 1, fit=f"{name} {method} {split}")
    payload = {"quick": quick, "budget": budget.__dict__, "seed": seed,
               "friction_head": friction_head, "mass_model": mass_model, "arms": laws,
               "rows": rows,
               "wall_seconds": time.perf_counter() - started}
    flat = [{"arm": r["arm"], "method": r["method"], "split": r["split"],
             "error_percent": r["held_out"]["all"]["error_percent"],
             "worst_joint_percent": max(r["held_out"]["all"]["per_joint"]),
             "sliding_error_percent": r["held_out"]["sliding"]["error_percent"],
             "g_mae_percent": r["held_out"]["g_mae_percent"],
             "f_mae_percent": r["held_out"]["f_mae_percent"],
             "train_seconds": r["train_seconds"]} for r in rows]
    write_outputs(out, "arms", payload, flat,
                  _markdown(rows, laws, quick, friction_head, mass_model))
    _plot(out / "arms.png", rows, arms, methods)
    return payload


def _f(v, digits=2) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def _markdown(rows, laws, quick: bool, friction_head: str | None, mass_model: str) -> str:
    lines = ["# Real arms: per-joint torque error of TS-PENN, PENN, MLP and least squares"
             + (" (quick mode: the budget is far too small for the bars)" if quick else ""),
             "",
             f"`penndyn train` defaults (mass model: {mass_model}"
             + (", from the arm's URDF" if mass_model == "chain" else "")
             + f"; friction head: {friction_head or 'structured'}); held-out motion. "
             "Error % = 100 ||tau_hat - tau_m|| / ||tau_m||, per joint on that joint's torque; "
             f"sliding: samples where every |qd| >= {SLIDING_SPEED} rad/s; g and f: MAE in % of "
             "mean |g| and mean |tau_f| (f on sliding samples).",
             ""]
    for name in dict.fromkeys(r["arm"] for r in rows):
        arm_rows = [r for r in rows if r["arm"] == name]
        coulomb = arm_rows[0]["coulomb"]
        agg, joint = BAR_COULOMB if coulomb else BAR_VISCOUS
        bar = (f"sliding <= {agg:g} %, every joint <= {joint:g} %, all samples <= "
               f"{ALL_SAMPLES_BAR:g} %" if coulomb else f"<= {agg:g} %, every joint <= {joint:g} %")
        law = laws[name]["description"]
        lines += [f"## {name} ({arm_rows[0]['dof']} DoF): {law}", "", f"Bar: {bar}; TS-PENN g "
                  f"<= {G_BAR:g} %, f <= {F_BAR:g} %.", "",
                  "| method | split | error % | per joint % | sliding % | g % | f % | train s "
                  "| bar |", "|---|---|---|---|---|---|---|---|---|"]
        for r in arm_rows:
            h = r["held_out"]
            meets = r.get("meets")
            verdict = ("" if meets is None else
                       "meets" if all(meets.values()) else
                       "MISSES " + ", ".join(k for k, v in meets.items() if not v))
            lines.append(
                f"| {r['method']} | {r['split']} | {_f(h['all']['error_percent'])} | "
                + " ".join(_f(v, 1) for v in h["all"]["per_joint"])
                + f" | {_f(h['sliding']['error_percent'])} | {_f(h['g_mae_percent'])} | "
                f"{_f(h['f_mae_percent'])} | {r['train_seconds']:.0f} | {verdict} |")
        lines.append("")
    lines += ["Extrapolation (speed: trained on the slower 70 % of the samples, tested on "
              "faster held-out samples; workspace: trained with joint 2 below its 70th "
              "percentile, tested above) compares PENN with the black-box MLP and least "
              "squares.", "", "![arms](arms.png)", ""]
    return "\n".join(lines)


def _plot(path: Path, rows, arms, methods) -> None:
    """Per-joint held-out error of each method, one panel per arm (log scale)."""
    plt = pyplot()
    fig, axes = plt.subplots(1, len(arms), figsize=(4.2 * len(arms), 3.8), squeeze=False)
    for ax, name in zip(axes[0], arms, strict=True):
        arm_rows = [r for r in rows if r["arm"] == name and r["split"] == "held-out"]
        width = 0.8 / max(len(arm_rows), 1)
        for i, r in enumerate(arm_rows):
            per_joint = r["held_out"]["all"]["per_joint"]
            x = np.arange(len(per_joint)) + (i - (len(arm_rows) - 1) / 2) * width
            ax.bar(x, np.maximum(per_joint, 1e-3), width, label=r["method"])
        ax.set_yscale("log")
        ax.set_title(name)
        dof = len(arm_rows[0]["held_out"]["all"]["per_joint"]) if arm_rows else 0
        ax.set_xticks(range(dof))
        ax.set_xlabel("joint (index from 0)")
        ax.set_ylabel("held-out torque error (%)")
        ax.grid(alpha=0.3, axis="y")
    axes[0, 0].legend(fontsize="small")
    fig.suptitle("Per-joint torque error on held-out motion")
    fig.tight_layout()
    save_png(fig, path)
