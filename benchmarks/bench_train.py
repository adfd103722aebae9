"""Training throughput and single-sample torque latency of penndyn's Lagrangian model.

    python benchmarks/bench_train.py [--rounds 5] [--steps 30] [--compile] [--json FILE]

For 3 and 7 DoF, hidden 4 x 64, batch 1024, 2 threads, it times one training step
(forward, loss, backward, fused Adam step) of

- penndyn: one forward-mode pass along qd and one hand-written reverse pass;
- reference A: autograd with create_graph for dH/dq (n + 1 reverse passes);
- reference B: the full forward-mode Jacobian of L (the prior LNN's way, dH/dq of
  shape (B, n, n, n) materialised);

interleaved in rounds, and prints median samples per second and the ratios. It checks
first that all three give the same torque. Then it times one single-sample torque from
Python: the numpy path the controller uses (NumpyTorque) and the torch path.

``--chain``: one training step of the chain mass model (TS-PENN's dynamics phase loss,
batch 1024: the batch gathered from the training arrays, loss, backward, Adam) for a
3-DoF (robot-a), a 6-DoF (ur5) and a 7-DoF (panda) arm, through the Newton-Euler
recursion in torch (before) and through joint torque regressors precomputed per sample
(after), at 1 and 2 threads, interleaved, and one full-batch pass (forward and backward
over all 20,000 samples) through the regressors, what each L-BFGS evaluation of the chain's
training costs (samples/s = 20,000 / its time); it checks first that both give the same
torque.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch
from torch.nn import functional as F

from penndyn import robots
from penndyn._io import atomic_write_text
from penndyn.models import LNN, ModelConfig, NumpyTorque, build


# -- the two references, written plainly ---------------------------------------------------
def cholesky_from_raw(model, raw):
    return model.mass.cholesky(raw)[0]


def torque_autograd(model, q, qd, qdd):
    """Reference A: dH/dq by autograd with create_graph."""
    q = q.detach().requires_grad_(True)
    raw = model.mass_net(q)
    m = model.n_entries
    L = cholesky_from_raw(model, raw[:, :m])
    H = L @ L.transpose(1, 2)
    h_qd = (H @ qd.unsqueeze(2)).squeeze(2)
    kinetic = 0.5 * (qd * h_qd).sum()
    d_kinetic = torch.autograd.grad(kinetic, q, create_graph=True)[0]
    h_dot_qd = torch.stack([
        (torch.autograd.grad(h_qd[:, i].sum(), q, create_graph=True)[0] * qd).sum(1)
        for i in range(q.shape[1])
    ], dim=1)
    return (H @ qdd.unsqueeze(2)).squeeze(2) + h_dot_qd - d_kinetic + raw[:, m:]


def torque_full_jacobian(model, q, qd, qdd):
    """Reference B: forward-mode Jacobian of the network output, dH/dq materialised."""
    n = q.shape[1]
    x = q
    jac = torch.eye(n, dtype=q.dtype).expand(q.shape[0], n, n)  # d x / d q, (B, width, n)
    for layer in model.mass_net.layers[:-1]:
        a = layer(x)
        x = torch.tanh(a)
        jac = (1 - x * x).unsqueeze(2) * torch.matmul(layer.weight, jac)
    last = model.mass_net.layers[-1]
    out = last(x)
    jac_out = torch.matmul(last.weight, jac)  # (B, outputs, n)
    m = model.n_entries
    L, ddiag = model.mass.cholesky(out[:, :m])
    dentries = torch.cat([ddiag.unsqueeze(2) * jac_out[:, :n], jac_out[:, n:m]], dim=1)
    dL = torch.einsum("bek,ef->bfk", dentries, model._scatter).reshape(-1, n, n, n)
    dL_k = dL.permute(0, 3, 1, 2)  # (B, k, n, n): dL/dq_k
    dH = dL_k @ L.transpose(1, 2).unsqueeze(1) + L.unsqueeze(1) @ dL_k.transpose(2, 3)
    h_dot = torch.einsum("bkij,bk->bij", dH, qd)
    d_kinetic = 0.5 * torch.einsum("bkij,bi,bj->bk", dH, qd, qd)
    H = L @ L.transpose(1, 2)
    c = (h_dot @ qd.unsqueeze(2)).squeeze(2) - d_kinetic
    return (H @ qdd.unsqueeze(2)).squeeze(2) + c + out[:, m:]


# -- timing ----------------------------------------------------------------------------------
def make_step(model, torque, batch):
    opt = torch.optim.Adam(model.parameters(), lr=1e-4, fused=True)

    def step():
        q, qd, qdd, tau = batch
        opt.zero_grad(set_to_none=True)
        loss = F.mse_loss(torque(q, qd, qdd), tau)
        loss.backward()
        opt.step()
    return step


def time_steps(step, steps):
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    return (time.perf_counter() - t0) / steps


def latency_us(fn, args, calls=2000):
    for _ in range(100):
        fn(*args)
    rounds = []
    for _ in range(10):
        t0 = time.perf_counter()
        for _ in range(calls // 10):
            fn(*args)
        rounds.append((time.perf_counter() - t0) / (calls // 10) * 1e6)
    return statistics.median(rounds)


def chain_steps(name: str, batch: int, samples: int = 20_000):
    """{"newton-euler": step, "regressor": step} of a chain TS-PENN on ``name``, each
    drawing a random batch of ``batch`` from ``samples`` stored states."""
    robot = robots.load(name)
    rows, gravity = robots.kinematic_chain(robot)
    n = robot.dof
    config = ModelConfig("tspenn", n, (64,) * 4, (32,) * 4, mass_model="chain",
                         kinematics=rows, gravity_vector=gravity)
    gen = torch.Generator().manual_seed(2)
    q, qd, qdd = (torch.randn(samples, n, generator=gen) for _ in range(3))
    pin_model = robots.chain_model(rows, gravity)
    y_dyn = torch.from_numpy(robots.torque_regressor(pin_model, q, qd, qdd, dtype="float32",
                                                     gravity=False))
    y_grav = torch.from_numpy(robots.gravity_regressor(pin_model, q, dtype="float32"))
    torch.manual_seed(0)
    models = {"newton-euler": build(config), "regressor": build(config)}
    models["regressor"].load_state_dict(models["newton-euler"].state_dict())
    tau = models["newton-euler"].virtual_torque(q, qd, qdd).detach()
    regressed = models["regressor"].regressed_virtual_torque(qd, qdd, y_dyn, y_grav).detach()
    gap = float((regressed - tau).abs().max() / tau.abs().max())
    assert gap < 1e-5, f"{name}: the regressor's torque is {gap:.1e} off the recursion's"
    tau = tau + 0.1 * torch.randn(tau.shape, generator=gen)

    def step_of(model, torque, arrays):
        for p in model.gravity_parameters():  # frozen, as in TS-PENN's step 2
            p.requires_grad_(False)
        params = [*model.mass_parameters(), *model.friction_parameters()]
        opt = torch.optim.Adam(params, lr=1e-4, fused=True)
        draw = torch.Generator().manual_seed(3)

        def step():
            pick = torch.randint(0, samples, (batch,), generator=draw)
            opt.zero_grad(set_to_none=True)
            batch_arrays = [x.index_select(0, pick) for x in arrays]  # as train gathers
            loss = F.mse_loss(torque(*batch_arrays[:-1]), batch_arrays[-1])
            loss.backward()
            opt.step()
        return step

    full = models["regressor"]
    full_params = [*full.mass_parameters(), *full.friction_parameters()]

    def full_batch():  # what one L-BFGS evaluation does: every sample, forward and backward
        for p in full_params:
            p.grad = None
        F.mse_loss(full.regressed_virtual_torque(qd, qdd, y_dyn, y_grav), tau).backward()

    full_batch.samples = samples
    return {"newton-euler": step_of(models["newton-euler"],
                                    models["newton-euler"].virtual_torque, (q, qd, qdd, tau)),
            "regressor": step_of(models["regressor"],
                                 models["regressor"].regressed_virtual_torque,
                                 (qd, qdd, y_dyn, y_grav, tau)),
            "regressor, full batch": full_batch}, gap


def chain_benchmark(args) -> dict:
    out = {}
    for name in ("robot-a", "ur5", "panda"):
        steps, gap = chain_steps(name, args.batch)
        entry = {"max_relative_torque_gap": gap}
        for threads in (1, 2):
            torch.set_num_threads(threads)
            for s in steps.values():
                s()  # warm-up
            times = {k: [] for k in steps}
            for _ in range(args.rounds):
                for k, s in steps.items():  # interleaved
                    times[k].append(time_steps(s, args.steps))
            rate = {k: getattr(steps[k], "samples", args.batch) / statistics.median(t)
                    for k, t in times.items()}
            full = rate["regressor, full batch"]
            entry[f"{threads}_threads"] = {
                "samples_per_s": rate, "ratio": rate["regressor"] / rate["newton-euler"],
                "full_batch_ratio": full / rate["newton-euler"]}
            print(f"chain {name} ({robots.load(name).dof} DoF), {threads} thread(s), samples/s "
                  f"(median of {args.rounds} rounds x {args.steps} steps): Newton-Euler "
                  f"{rate['newton-euler']:,.0f}, regressor {rate['regressor']:,.0f} "
                  f"({rate['regressor'] / rate['newton-euler']:.1f}x), full batch through the "
                  f"regressor {full:,.0f} ({full / rate['newton-euler']:.1f}x)")
        out[name] = entry
    torch.set_num_threads(2)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--compile", action="store_true", help="also time torch.compile")
    parser.add_argument("--chain", action="store_true",
                        help="time the chain mass model's step instead (see above)")
    parser.add_argument("--json", metavar="FILE")
    args = parser.parse_args()
    if args.chain:
        results = {"batch": args.batch, "chain": chain_benchmark(args)}
        if args.json:
            atomic_write_text(args.json, json.dumps(results, indent=2) + "\n")
        return
    torch.set_num_threads(2)
    results = {"batch": args.batch, "threads": 2, "hidden": [64] * 4, "dof": {}}
    for dof in (3, 7):
        torch.manual_seed(0)
        gen = torch.Generator().manual_seed(1)
        batch = tuple(torch.randn(args.batch, dof, generator=gen) for _ in range(4))
        models = {name: LNN(dof) for name in ("penndyn", "autograd", "jacobian")}
        for m in models.values():
            m.load_state_dict(models["penndyn"].state_dict())
        fns = {
            "penndyn": models["penndyn"].virtual_torque,
            "autograd": lambda q, qd, qdd, m=models["autograd"]: torque_autograd(m, q, qd, qdd),
            "jacobian": lambda q, qd, qdd, m=models["jacobian"]: torque_full_jacobian(
                m, q, qd, qdd),
        }
        ref = fns["penndyn"](*batch[:3]).detach()
        for name in ("autograd", "jacobian"):
            diff = (fns[name](*batch[:3]).detach() - ref).abs().max() / ref.abs().max()
            assert diff < 1e-4, f"{name} disagrees with penndyn by {diff:.2e}"
        steps = {name: make_step(models[name], fns[name], batch) for name in fns}
        compile_cost = None
        if args.compile:
            cm = LNN(dof)
            t0 = time.perf_counter()
            compiled = torch.compile(cm.virtual_torque, dynamic=False)
            steps["penndyn compiled"] = make_step(cm, compiled, batch)
            steps["penndyn compiled"]()
            compile_cost = time.perf_counter() - t0
        for s in steps.values():
            s()  # warm-up
        times = {name: [] for name in steps}
        for _ in range(args.rounds):
            for name, s in steps.items():  # interleaved
                times[name].append(time_steps(s, args.steps))
        rate = {name: args.batch / statistics.median(t) for name, t in times.items()}
        single = [torch.randn(1, dof) for _ in range(3)]
        numpy_single = [x.double().numpy()[0] for x in single]
        fast = NumpyTorque(models["penndyn"])
        with torch.no_grad():
            torch_us = latency_us(models["penndyn"].torque, single)
        numpy_us = latency_us(fast, numpy_single)
        entry = {
            "samples_per_s": rate,
            "ratio_vs_autograd": rate["penndyn"] / rate["autograd"],
            "ratio_vs_jacobian": rate["penndyn"] / rate["jacobian"],
            "single_sample_us": {"numpy (controller path)": numpy_us, "torch": torch_us},
            "compile_seconds": compile_cost,
        }
        results["dof"][dof] = entry
        print(f"{dof}-DoF training samples/s (median of {args.rounds} rounds x "
              f"{args.steps} steps):")
        for name, r in rate.items():
            print(f"  {name:<18} {r:>11,.0f}  ({r / rate['penndyn']:.2f} x penndyn)")
        print(f"  penndyn is {entry['ratio_vs_autograd']:.2f}x autograd create_graph, "
              f"{entry['ratio_vs_jacobian']:.2f}x full forward Jacobian")
        if compile_cost is not None:
            print(f"  compile cost {compile_cost:.1f} s")
        print(f"  single-sample torque: numpy {numpy_us:.1f} us, torch {torch_us:.1f} us")
    if args.json:
        atomic_write_text(args.json, json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
