"""The loop over a phase: Adam over mini-batches on a cosine schedule with early
stopping, or full-batch L-BFGS for a chain model through its regressors; divergence
and convergence."""

from __future__ import annotations

import copy
import math
import time
from typing import Any

import torch

from penndyn.progress import Task
from penndyn.train import _folder as folder
from penndyn.train._chain_fit import warm_start
from penndyn.train._checkpoint import load_optimizer, write_checkpoint
from penndyn.train._config import TrainConfig, TrainingDiverged, config_dict
from penndyn.train._phases import Phase, PhaseTensors, loss_fn, param_groups
from penndyn.train._state import Best, RunState

#: A run counts as converged when its best validation loss came at least this fraction
#: of the budget before the end (its patience ran out or it improved no more), or when
#: the last 10 % of the budget lowered the training loss by less than CONVERGED_GAIN.
CONVERGED_GAIN = 0.01


#: A chain phase through regressors (``_run_lbfgs_phase``): L-BFGS iterations per round,
#: its history, the most rounds, the relative training-loss gain of a round below which
#: it stops, and the rounds without a better validation loss after which it stops.
LBFGS_ITERATIONS = 20
LBFGS_HISTORY = 200
LBFGS_ROUNDS = 100
LBFGS_TOLERANCE = 1e-3
LBFGS_PATIENCE = 5
#: A stage also ends once its training loss is under this fraction of the mean squared
#: target: an RMS error under 0.001 % of the RMS torque, below any bar and any sensor's
#: noise (robot-coulomb's TS-PENN crept on from 1.6e-9 to 1.8e-10 over 95 rounds, 18 s;
#: at 1e-8, 0.01 %, the UR5's PENN stopped at 0.012 % where it had reached 0.006 %).
LBFGS_RESOLVED = 1e-10
#: The most iterations of the polish on the normal equations (``_polish``).
POLISH_ITERATIONS = 2000


def run_phase(run: RunState, phase: Phase, p_index: int, first_epoch: int,
              state: dict[str, Any] | None) -> float:
    """Train ``phase`` (the ``p_index``-th of ``run``) from ``first_epoch`` (resuming the
    checkpoint's ``state`` if given); the model ends with the phase's best validation
    weights. Returns the compile time (s)."""
    model, config = run.model, run.config
    for p in model.gravity_parameters():  # TS-PENN step 2: g stays as step 1 left it
        p.requires_grad_(not phase.frozen_gravity)
    batches = PhaseTensors.of(model, phase, run.regressors)
    if batches.regressed and config.chain_optimizer == "lbfgs":
        _run_lbfgs_phase(run, phase, p_index, first_epoch, state, batches)
        return 0.0
    lr_start = phase.learning_rate or config.learning_rate
    lr_end = min(config.final_learning_rate, lr_start)
    optimizer = torch.optim.Adam(param_groups(model, phase.params, config), lr=lr_start,
                                 weight_decay=config.weight_decay, fused=True)
    best = Best()
    if state is not None:
        load_optimizer(optimizer, state)
        best = Best.of(state)
    compiled = config.compile and phase.target == "torque" and not batches.regressed
    loss = loss_fn(model, phase.target, compiled, phase.joint_weights)
    compile_seconds = 0.0
    if compiled:
        t0 = time.perf_counter()
        loss(*(x[:config.batch_size] for x in batches.train)).backward()
        optimizer.zero_grad(set_to_none=True)
        compile_seconds = time.perf_counter() - t0
    with Task(run.progress, f"train {run.model_config.kind} ({phase.name})", phase.epochs,
              "epoch") as task:
        for epoch in range(first_epoch, phase.epochs):
            lr = lr_end + 0.5 * (lr_start - lr_end) * (
                1 + math.cos(math.pi * epoch / phase.epochs))
            train_loss = _epoch(model, optimizer, loss, batches, config, p_index, epoch, lr)
            val_loss = train_loss
            if batches.val is not None:
                with torch.no_grad():
                    val_loss = float(loss_fn(model, phase.target, False,
                                                 phase.joint_weights)(*batches.val))
            if not (math.isfinite(train_loss) and math.isfinite(val_loss)):
                _diverged(run, best, epoch, phase)
            improved = best.offer(model, val_loss, epoch)
            run.record({"phase": phase.name, "phase_index": p_index, "epoch": epoch,
                        "train_loss": train_loss, "val_loss": val_loss, "lr": lr,
                        "best": improved})
            task.step(epoch + 1, train_loss=train_loss, val_loss=val_loss)
            if run.out_dir is not None and ((epoch + 1) % config.checkpoint_every == 0):
                write_checkpoint(run, optimizer, best, p_index, epoch + 1)
            if best.bad >= (phase.patience or config.patience):
                break
    if best.weights is not None:
        model.load_state_dict(best.weights)
    if run.out_dir is not None:  # phase done: the next one starts from here
        write_checkpoint(run, None, Best(weights=best.weights), p_index + 1, 0)
    return compile_seconds


def _run_lbfgs_phase(run: RunState, phase: Phase, p_index: int, first_epoch: int,
                     state: dict[str, Any] | None, batches: PhaseTensors) -> None:
    """A chain model's phase through its regressors: full-batch L-BFGS (strong Wolfe line
    search) on the phase's loss over all its training samples, in rounds of
    ``LBFGS_ITERATIONS`` iterations (one log record each; at most the phase's epochs and
    ``LBFGS_ROUNDS`` in all), keeping the round of best validation loss. A torque phase
    starts from the consistent least-squares fit (``warm_start``) and, with the speeds
    held, L-BFGS on its normal equations (``_polish``: the same loss, exact, at a gram
    product per iteration). Two stages: the friction head's speeds (vc, vs) held at their
    start until a round lowers the training loss by less than ``LBFGS_TOLERANCE``
    (relative), then everything until the same; either also ends when the validation
    loss has not improved for ``LBFGS_PATIENCE`` rounds, or once the training loss is
    under ``LBFGS_RESOLVED`` of the mean squared target. (Free from the start, L-BFGS's
    first long steps can drop a joint's Stribeck term to zero, where its speed has no
    gradient left: robot-coulomb's joint 3 ended at 1.3 % so.) A round costs about an
    epoch of Adam, and the optimum of a few hundred link parameters takes tens of rounds
    where Adam takes hundreds of epochs (docs/models.md). The checkpoint is written when
    the phase ends, so a run killed inside it repeats the phase whole: a resumed run
    gives the same weights."""
    model = run.model
    for p in model.gravity_parameters():
        p.requires_grad_(not phase.frozen_gravity)
    free = [p for p in phase.params if p.requires_grad]
    speeds = set()
    if model.friction_head is not None:
        head = model.friction_head
        speeds = {id(head.log_coulomb_velocity), id(head.raw_stribeck_velocity)}
    stages = [[p for p in free if id(p) not in speeds], free]
    if len(stages[0]) == len(free) or not stages[0]:
        stages = [free]
    loss = loss_fn(model, phase.target, False, phase.joint_weights)
    gravity_loss = loss_fn(model, "gravity", False)

    def objective() -> torch.Tensor:
        total = loss(*batches.train)
        if batches.anchor is not None:
            total = total + gravity_loss(*batches.anchor)
        return total

    best = Best()
    if state is not None and state["best_epoch"] >= 0:
        best = Best.of(state)
    rounds = min(phase.epochs, LBFGS_ROUNDS)
    epoch, iterations = first_epoch, 0
    if phase.target == "torque" and first_epoch == 0:
        with torch.no_grad():
            before, weights = float(objective()), copy.deepcopy(model.state_dict())
            quadratic = warm_start(model, batches.train, phase.frozen_gravity,
                                   anchored=batches.anchor is not None,
                                   weights=phase.joint_weights)
            started = float(objective())
            if not started < before:  # a start only where it helps
                model.load_state_dict(weights)
                quadratic = None
        if quadratic is not None:
            iterations = _polish(model, quadratic, stages[0], objective, started)
    square = torch.square(batches.train[3])
    if phase.joint_weights is not None:
        square = square * torch.tensor(phase.joint_weights, dtype=square.dtype)
    resolved = LBFGS_RESOLVED * float(square.mean())  # of the loss's own weighting
    model.train()
    with Task(run.progress, f"train {run.model_config.kind} ({phase.name}, L-BFGS)", rounds,
              "round") as task:
        for stage, params in enumerate(stages):
            optimizer = torch.optim.LBFGS(params, lr=1.0, max_iter=LBFGS_ITERATIONS,
                                          history_size=LBFGS_HISTORY,
                                          line_search_fn="strong_wolfe",
                                          tolerance_grad=0.0, tolerance_change=0.0)

            def closure(optimizer=optimizer) -> torch.Tensor:
                optimizer.zero_grad(set_to_none=True)
                value = objective()
                value.backward()
                return value

            done_before = iterations
            best.bad = 0
            while epoch < rounds:
                with torch.no_grad():
                    before = float(objective())
                optimizer.step(closure)
                iterations = done_before + int(optimizer.state[params[0]].get("n_iter", 0))
                with torch.no_grad():
                    train_loss = float(objective())
                    val_loss = train_loss if batches.val is None else float(
                        loss(*batches.val))
                if not (math.isfinite(train_loss) and math.isfinite(val_loss)):
                    _diverged(run, best, epoch, phase)
                improved = best.offer(model, val_loss, epoch)
                run.record({"phase": phase.name, "phase_index": p_index, "epoch": epoch,
                            "train_loss": train_loss, "val_loss": val_loss, "lr": 1.0,
                            "best": improved, "optimizer": "lbfgs", "stage": stage,
                            "iterations": iterations})
                task.step(epoch + 1, train_loss=train_loss, val_loss=val_loss)
                epoch += 1
                gain = (before - train_loss) / before if before > 0 else 0.0
                if gain < LBFGS_TOLERANCE or best.bad >= LBFGS_PATIENCE or \
                        train_loss < resolved:
                    break
            if best.weights is not None:  # the next stage starts from the best round
                model.load_state_dict(best.weights)
    if run.out_dir is not None:  # phase done: the next one starts from here
        write_checkpoint(run, None, Best(weights=best.weights), p_index + 1, 0)


def _polish(model, quadratic, params, objective, started: float) -> int:
    """L-BFGS on the phase's loss as the normal equations give it (speeds held: exact,
    and an iteration costs a product with a gram of a few hundred columns instead of a
    pass over every sample's regressor), from the least-squares start made consistent,
    in float64 (the model cast for it and back: in float32 the line search stalled on
    the UR5's PENN at a mean squared loss of 7e-7, 0.012 %), to where L-BFGS stops
    (``POLISH_ITERATIONS`` at most); kept where the phase's own loss fell. The
    iterations it took."""
    weights = copy.deepcopy(model.state_dict())
    dtype = next(model.parameters()).dtype
    model.double()
    try:
        optimizer = torch.optim.LBFGS(params, lr=1.0, max_iter=POLISH_ITERATIONS,
                                      history_size=LBFGS_HISTORY,
                                      line_search_fn="strong_wolfe",
                                      tolerance_grad=0.0, tolerance_change=0.0)

        def closure() -> torch.Tensor:
            optimizer.zero_grad(set_to_none=True)
            value = quadratic.loss(model)
            value.backward()
            return value

        optimizer.step(closure)
        taken = int(optimizer.state[params[0]].get("n_iter", 0))
    finally:
        model.to(dtype)
        for p in params:
            p.grad = None
    with torch.no_grad():
        if not float(objective()) < started:
            model.load_state_dict(weights)
            return 0
    return taken


def _epoch(model, optimizer, loss, batches: PhaseTensors, config, p_index: int,
           epoch: int, lr: float) -> float:
    """One pass over the phase's training samples in a seeded random order at learning
    rate ``lr``; the mean training loss."""
    for group in optimizer.param_groups:
        group["lr"] = lr * group.get("gain", 1.0)
    gen = torch.Generator().manual_seed(config.seed * 1_000_003 + p_index * 7919 + epoch)
    n = batches.train[0].shape[0]
    perm = torch.randperm(n, generator=gen)
    gravity_loss = loss_fn(model, "gravity", False) if batches.anchor is not None else None
    total = 0.0
    model.train()
    for i in range(0, n, config.batch_size):
        pick = perm[i:i + config.batch_size]
        optimizer.zero_grad(set_to_none=True)
        value = loss(*(x.index_select(0, pick) for x in batches.train))
        if batches.anchor is not None:
            pick = torch.randint(0, batches.anchor[0].shape[0], (config.batch_size,),
                                 generator=gen)
            value = value + gravity_loss(*(x if x is None else x.index_select(0, pick)
                                           for x in batches.anchor))
        value.backward()
        optimizer.step()
        total += float(value.detach()) * min(config.batch_size, n - i)
    return total / n


def _diverged(run: RunState, best: Best, epoch: int, phase: Phase) -> None:
    where = ""
    if best.weights is not None:
        run.model.load_state_dict(best.weights)
        if run.out_dir is not None:
            folder.save_model(run.model, run.out_dir, {"train": config_dict(run.config),
                                                       "diverged_at_epoch": epoch})
            where = f"; kept the last good weights (epoch {best.epoch}) in {run.out_dir}"
    raise TrainingDiverged(
        f"training diverged in phase {phase.name!r} at epoch {epoch} (loss is NaN or inf)"
        f"{where}; lower the learning rate (now {run.config.learning_rate:g}) or check the "
        "data"
    )


def convergence(log: list[dict[str, Any]], phases: list[Phase], config: TrainConfig
                 ) -> dict[str, Any]:
    """Whether the last phase that fits the torque converged: it stopped on its patience,
    or its last tenth of epochs lowered the training loss by less than CONVERGED_GAIN
    (relative); and the optimizer steps of every phase (L-BFGS iterations where a chain
    phase ran L-BFGS)."""
    steps = 0
    for ph in phases:
        rows = [r for r in log if r["phase"] == ph.name]
        if rows and rows[-1].get("optimizer") == "lbfgs":
            steps += int(rows[-1]["iterations"])
        else:
            steps += max(1, math.ceil(len(ph.train) / config.batch_size)) * len(rows)
    main = [ph for ph in phases if ph.target == "torque" and ph.epochs > 0]
    if not main:
        return {"converged": None, "optimizer_steps": steps}
    phase = main[-1]
    rows = [r for r in log if r["phase"] == phase.name]
    if not rows:
        return {"converged": None, "optimizer_steps": steps}
    lbfgs = rows[-1].get("optimizer") == "lbfgs"
    stopped = len(rows) < (min(phase.epochs, LBFGS_ROUNDS) if lbfgs else phase.epochs)
    tenth = max(1, len(rows) // 10)
    before = rows[-tenth - 1]["train_loss"] if len(rows) > tenth else rows[0]["train_loss"]
    gain = (before - rows[-1]["train_loss"]) / before if before > 0 else 0.0
    return {"converged": bool(stopped or gain < CONVERGED_GAIN),
            "stopped_early": stopped, "last_tenth_train_loss_gain": float(gain),
            "epochs_budget": {ph.name: ph.epochs for ph in phases if ph.epochs > 0},
            "optimizer_steps": steps}
