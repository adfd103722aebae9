"""Fig. 1 with the firmware in the loop: int8 TS-PENN on the STM32F4 at 200 Hz and 1 kHz.

``penndyn reproduce fig1-pil``: TS-PENN is trained on robot-friction as in Fig. 5, its
int8 firmware (calibrated on the training set) computes the computed-torque law's
feedforward each period on QEMU's netduinoplus2 (``embedded.pil_control``), and the plant
is simulated in Python. The bars of the issue: at 200 Hz (the paper's 5 ms deadline) no
deadline missed and the tracking RMS within twice the Python float model's. The same loop
at 1 kHz shows what the board can and cannot do.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from penndyn import robots
from penndyn._plotting import pyplot, save_png
from penndyn.embedded import pil_control
from penndyn.reproduce._common import Budget, training_data, write_outputs
from penndyn.reproduce.fig5 import CONFIGS, REFINE_EPOCHS, ROBOT
from penndyn.train import TrainConfig, train

RATES = (200.0, 1000.0)
TRACKING_FACTOR = 2.0
TARGET = "stm32f4"


def reproduce_fig1_pil(out: Path, quick: bool = False, seed: int = 0, progress: bool = False,
                       threads: int = 2) -> dict[str, Any]:
    """Run it; writes fig1-pil.{md,csv,json} and fig1-pil.png to ``out``."""
    started = time.perf_counter()
    budget = Budget.quick() if quick else Budget.full(trajectories=40, static_poses=True)
    seconds = 1.0 if quick else 10.0
    data = training_data(ROBOT, budget, seed)
    config = TrainConfig(epochs=budget.epochs, static_epochs=budget.static_epochs, seed=seed,
                         min_static=10 if quick else 100, threads=threads,
                         refine_epochs=min(REFINE_EPOCHS, budget.epochs))
    model = train(data, replace(CONFIGS["TS-PENN"]), config, alpha="scalar").model
    robot = robots.load(ROBOT)
    results, runs = {}, {}
    for rate in RATES:
        r = pil_control(model, robot, TARGET, int8=True, calibration=(data.q, data.qd),
                        rate=rate, seconds=seconds, seed=12345, progress=progress,
                        allow_missed=True)  # 1 kHz is shown missing its deadlines
        rep = dict(r.report)
        rep["meets"] = {"deadlines": rep["missed_deadlines"] == 0,
                        "tracking": rep["tracking_ratio_firmware_over_python"]
                        <= TRACKING_FACTOR}
        results[f"{rate:g}"] = rep
        runs[f"{rate:g}"] = r
    payload = {"quick": quick, "robot": ROBOT, "target": TARGET, "seconds": seconds,
               "results": {k: {kk: vv for kk, vv in v.items() if kk != "per_step"}
                           for k, v in results.items()},
               "per_step": {k: v["per_step"] for k, v in results.items()},
               "wall_seconds": time.perf_counter() - started}
    rows = [{"rate_hz": v["rate_hz"], "missed_deadlines": v["missed_deadlines"],
             "worst_ms": v["worst_step"]["latency_ms"], "period_ms": v["period_ms"],
             **{f"tracking_{k.replace(' ', '_')}": x for k, x in v["tracking_rms_rad"].items()}}
            for v in results.values()]
    write_outputs(out, "fig1-pil", payload, rows, _markdown(results, quick, seconds))
    _plot(out / "fig1-pil.png", runs)
    return payload


def _markdown(results, quick: bool, seconds: float) -> str:
    lines = ["# Fig. 1 with the firmware in the loop: int8 TS-PENN on the STM32F4"
             + (" (quick mode: tiny budget)" if quick else ""), "",
             f"{ROBOT}, {seconds:g} s of an unseen reference; the torque of each period "
             "computed by the int8 firmware in QEMU's netduinoplus2 (instructions counted "
             "with -icount, cycles estimated from the Cortex-M4's timings); the same sampled "
             "loop with the Python float64 model and with the true model.", "",
             "| rate | deadline | worst step | missed | tracking RMS firmware / Python float / "
             "true (rad) | firmware / Python | bars |", "|---|---|---|---|---|---|---|"]
    for v in results.values():
        t = v["tracking_rms_rad"]
        bars = ", ".join(f"{k} {'meets' if ok else 'MISSES'}" for k, ok in v["meets"].items())
        lines.append(
            f"| {v['rate_hz']:g} Hz | {v['period_ms']:.3g} ms | "
            f"{v['worst_step']['latency_ms']:.3f} ms | {v['missed_deadlines']} / {v['steps']} | "
            f"{t['firmware']:.3g} / {t['python float model']:.3g} / {t['true model']:.3g} | "
            f"{v['tracking_ratio_firmware_over_python']:.2f} | {bars} |")
    lines += ["", f"Bars: no deadline missed; tracking RMS within {TRACKING_FACTOR:g} x the "
              "Python float model's. The torque is applied at the sample instant in all "
              "three loops (the compute delay is reported, not simulated).", "",
              "![fig1-pil](fig1-pil.png)", ""]
    return "\n".join(lines)


def _plot(path: Path, runs) -> None:
    plt = pyplot()
    fig, axes = plt.subplots(2, len(runs), figsize=(6 * len(runs), 7), squeeze=False)
    for col, (rate, r) in enumerate(runs.items()):
        ax = axes[0, col]
        for name, run in r.runs.items():
            err = np.linalg.norm(run.q_ref - run.q, axis=1)
            ax.semilogy(run.t, np.maximum(err, 1e-12), label=name, lw=0.8)
        ax.set_title(f"{rate} Hz: tracking error |q_ref - q|")
        ax.set_xlabel("t (s)")
        ax.set_ylabel("rad")
        ax.legend(fontsize="small")
        ax = axes[1, col]
        steps = r.report["per_step"]
        ax.plot(steps["t_s"], steps["latency_ms"], lw=0.8, label="firmware step")
        ax.axhline(r.report["period_ms"], color="r", ls="--", label="deadline (period)")
        ax.set_xlabel("t (s)")
        ax.set_ylabel("ms")
        ax.set_ylim(0, 1.2 * max(r.report["period_ms"], max(steps["latency_ms"])))
        ax.set_title(f"{rate} Hz: step latency ({r.report['missed_deadlines']} missed)")
        ax.legend(fontsize="small")
    for a in axes.flat:
        a.grid(alpha=0.3)
    fig.suptitle("int8 TS-PENN firmware in the loop on the STM32F4 (QEMU)")
    fig.tight_layout()
    save_png(fig, path)
