"""One controller step from Python: numpy snapshot, torch, and the generated C on the host.

    python benchmarks/bench_control.py [--rounds 7] [--json FILE]

For a 3-DoF TS-PENN (H 4 x 64, g 4 x 32, f 3 x 32) and a 7-DoF one, it times
``control.step_time_us`` (the computed-torque law plus the model's torque for one state)
with each backend, interleaved in rounds on one thread, and prints the medians and the
ratios to the numpy path. The host C is ``embedded.host_dynamics`` (gcc, -O3, this
machine's vector instructions). Needs gcc. Target: the host C step <= 10 us.
"""

from __future__ import annotations

import argparse
import json
import statistics

import numpy as np
import torch

from penndyn._io import atomic_write_text
from penndyn.control import step_time_us
from penndyn.embedded import host_dynamics, random_model
from penndyn.models import ModelConfig, NumpyTorque


def torch_dynamics(model):
    model = model.float().eval()

    def dynamics(q, qd, qdd):
        with torch.no_grad():
            x = [torch.from_numpy(np.asarray(v, np.float32)) for v in (q, qd, qdd)]
            return model.torque(*x).double().numpy()
    return dynamics


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--json")
    args = parser.parse_args()
    torch.set_num_threads(1)
    report = {}
    for dof in (3, 7):
        config = ModelConfig("tspenn", dof, (64,) * 4, gravity_hidden=(32,) * 4,
                             friction_hidden=(32,) * 3)
        model, _ = random_model(config, seed=0)
        backends = {"numpy": NumpyTorque(model), "torch": torch_dynamics(model),
                    "host C": host_dynamics(model)}
        x = [np.random.default_rng(1).normal(size=(1, dof)) for _ in range(3)]
        ref = backends["numpy"](*x)
        for name, f in backends.items():
            err = float(np.max(np.abs(f(*x) - ref)) / np.max(np.abs(ref)))
            assert err < 1e-4, (name, err)
        times = {name: [] for name in backends}
        for _ in range(args.rounds):
            for name, f in backends.items():
                times[name].append(step_time_us(f, dof))
        med = {name: statistics.median(v) for name, v in times.items()}
        report[f"{dof}-DoF"] = {"median_us": med, "rounds": times}
        print(f"{dof}-DoF TS-PENN 4x64, one controller step (median of {args.rounds} rounds):")
        for name, v in med.items():
            print(f"  {name:<7} {v:8.2f} us   x{med['numpy'] / v:5.1f} vs numpy")
        print(f"  host C <= 10 us: {'meets' if med['host C'] <= 10 else 'MISSES'}")
    if args.json:
        atomic_write_text(args.json, json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    main()
