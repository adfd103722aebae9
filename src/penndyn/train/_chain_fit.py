"""The chain mass model's warm start: physically consistent least squares on its regressor.

The virtual torque a chain model is trained on is linear in its links' parameters theta
(m, m c, I about the joint frame's origin per link), its armatures and, with the friction
head's speeds vc and vs held, its friction coefficients:

    tau' = S (Y theta + a qdd + Yg theta_g) + Fv qd + Fc s + Fa s^2 + Fs exp(-(qd/vs)^2) s

with S = alpha k per joint and s = tanh(qd / vc). ``warm_start`` solves that linear
least-squares problem over all the phase's samples (normal equations in float64,
accumulated in chunks, with a ridge of ``RIDGE`` in column-normalized units that keeps
the combinations the data cannot tell apart at the model's current values), then puts
the solution back into the model's constrained parameters: each link's pseudo-inertia
J projected onto the positive semi-definite cone (eigenvalues raised to ``FLOOR`` times
the chain's scale m0 l0^2), armatures and coefficients raised to their floors. L-BFGS
then starts next to the optimum instead of at masses on the joint axes, which on
robot-7dof took it 60 rounds of slow progress and 100 rounds to end at 0.29 %
(docs/models.md). The start is kept only where it lowers the phase's training loss.
"""

from __future__ import annotations

import torch

#: Ridge weight in units of each column's own squared norm, that norm taken at least
#: RIDGE_FLOOR times the mean column's.
RIDGE = 1e-9
RIDGE_FLOOR = 1e-6
#: Smallest eigenvalue of a projected pseudo-inertia, in units of m0 l0^2.
FLOOR = 1e-6
#: Samples per chunk of the normal equations.
CHUNK = 8192
#: Coulomb speeds vc (rad/s) the start tries beside the head's own, all joints alike: the
#: one whose least squares fits best is kept (tanh(qd / vc) is the friction's one
#: nonlinearity that L-BFGS moves slowly, a round of 20 iterations at a time).
COULOMB_VELOCITY_GRID = (0.001, 0.002, 0.005, 0.02, 0.05)


def warm_start(model, train: tuple[torch.Tensor, ...], frozen_gravity: bool) -> None:
    """Set ``model``'s chain (and friction head) to the consistent least-squares fit of the
    regressed batch ``train`` = (q, qd, qdd, tau', Y without gravity, Yg) (see
    ``_train._PhaseTensors``); with ``frozen_gravity`` (TS-PENN's step 2) the gravity
    chain's g is held and only the chain's dynamics and the friction are fitted."""
    chain = model.chain
    n = chain.dof
    head = model.friction_head
    if model.friction_net is not None:  # a network's friction is not linear in anything
        return
    qd, qdd, tau, y_dyn, y_grav = (t.double() for t in train[1:])
    scale = (1.0 / model.torque_output_scale()).double()  # S = alpha k (n,)
    separate = model.gravity_chain is not None
    with torch.no_grad():
        held = None
        if separate:
            held = model.gravity_chain.regressed_gravity(
                y_grav.to(next(model.parameters()).dtype)).double()
            if not frozen_gravity:
                return  # step 3 trains both chains from step 2's end: nothing to start
        coefficients = head.coefficients(torch.float64) if head is not None else None
        x0 = _current(model, coefficients)
    target = tau if held is None else tau - scale * held
    candidates = [None] if head is None else [
        coefficients["coulomb_velocity"],
        *(torch.full((n,), v, dtype=torch.float64) for v in COULOMB_VELOCITY_GRID)]
    best = None
    for vc in candidates:
        gram, right = _normal_equations(y_dyn, y_grav, qd, qdd, target, scale, separate,
                                        vc, coefficients)
        # each column's ridge in units of its own squared norm, and at least of the mean
        # column's: a column the data hardly reach (a first moment along its joint's
        # axis, nonzero by rounding) stays where it is instead of running off to 1e7
        norms = gram.diagonal().clamp_min(RIDGE_FLOOR * float(gram.diagonal().mean()))
        ridge = RIDGE * torch.diag(norms)
        try:
            x = torch.linalg.solve(gram + ridge, right + ridge @ x0)
        except torch.linalg.LinAlgError:
            continue
        if not bool(torch.isfinite(x).all()):
            continue
        loss = float(x @ gram @ x - 2 * x @ right)  # + |target|^2, the same for all
        if best is None or loss < best[0]:
            best = (loss, x, vc)
    if best is None:
        return
    _, x, vc = best
    if vc is not None:
        coefficients = {**coefficients, "coulomb_velocity": vc}
        with torch.no_grad():
            head.log_coulomb_velocity.copy_(torch.log(vc))
    _set(model, x, coefficients)


def _normal_equations(y_dyn, y_grav, qd, qdd, target, scale, separate, vc, coefficients):
    """(A^T A, A^T b) of the linear problem, accumulated over chunks of samples."""
    n = qd.shape[1]
    columns = 11 * n + (4 * n if vc is not None else 0)
    gram = torch.zeros(columns, columns, dtype=torch.float64)
    right = torch.zeros(columns, dtype=torch.float64)
    gravity_index = (10 * torch.arange(n)[:, None] + torch.arange(4)).reshape(-1)
    for start in range(0, len(target), CHUNK):
        part = slice(start, start + CHUNK)
        rows = y_dyn[part].clone()
        if not separate:  # PENN: g from the same chain
            rows[:, :, gravity_index] += y_grav[part]
        blocks = [rows * scale[:, None], torch.diag_embed(qdd[part] * scale)]
        if vc is not None:
            v = qd[part]
            s = torch.tanh(v / vc)
            e = torch.exp(-(v / coefficients["stribeck_velocity"]) ** 2)
            blocks += [torch.diag_embed(f) for f in (v, s, s * s, e * s)]
        a = torch.cat(blocks, dim=2).reshape(-1, columns)
        gram += a.T @ a
        right += a.T @ target[part].reshape(-1)
    return gram, right


def _current(model, coefficients) -> torch.Tensor:
    """x0: the model's theta, armatures and friction coefficients, float64."""
    chain = model.chain
    parts = [chain.parameter_vector().double(), chain.armature().double()]
    if coefficients is not None:
        parts += [coefficients[k] for k in ("viscous", "coulomb", "asymmetry", "stribeck")]
    return torch.cat(parts)


def _set(model, x: torch.Tensor, coefficients) -> None:
    chain = model.chain
    n = chain.dof
    theta = x[:10 * n].reshape(n, 10)
    floor = FLOOR * float(chain._armature_scale)
    with torch.no_grad():
        chain.set_inertial_parameters(_consistent(theta, floor),
                                      x[10 * n:11 * n].clamp_min(2 * chain._floor()))
        if coefficients is None:
            return
        head = model.friction_head
        viscous, coulomb, asymmetry, stribeck = x[11 * n:].reshape(4, n)
        tiny = 1e-9 * max(1.0, float(x[11 * n:].abs().max()))
        coulomb = coulomb.clamp_min(tiny)
        head.raw_viscous.copy_(_inverse_softplus(viscous.clamp_min(tiny)))
        head.raw_coulomb.copy_(_inverse_softplus(coulomb))
        head.raw_stribeck.copy_(_inverse_softplus(stribeck.clamp_min(tiny)))
        head.asymmetry.copy_(torch.atanh((asymmetry / coulomb).clamp(-0.99, 0.99)))


def _consistent(theta: torch.Tensor, floor: float) -> torch.Tensor:
    """theta (n, 10) with each link's pseudo-inertia projected onto J >= floor 1."""
    m, h = theta[:, 0], theta[:, 1:4]
    xx, xy, yy, xz, yz, zz = theta[:, 4:].unbind(1)
    inertia = torch.stack([xx, xy, xz, xy, yy, yz, xz, yz, zz], dim=1).view(-1, 3, 3)
    trace = inertia.diagonal(dim1=1, dim2=2).sum(1)
    j = torch.zeros(len(theta), 4, 4, dtype=torch.float64)
    j[:, :3, :3] = 0.5 * trace[:, None, None] * torch.eye(3, dtype=torch.float64) - inertia
    j[:, :3, 3] = j[:, 3, :3] = h
    j[:, 3, 3] = m
    values, vectors = torch.linalg.eigh(j)
    j = vectors @ torch.diag_embed(values.clamp_min(floor)) @ vectors.transpose(1, 2)
    sigma = j[:, :3, :3]
    inertia = sigma.diagonal(dim1=1, dim2=2).sum(1)[:, None, None] * torch.eye(
        3, dtype=torch.float64) - sigma
    return torch.cat([j[:, 3, 3, None], j[:, :3, 3], inertia[:, [0, 0, 1, 0, 1, 2],
                                                             [0, 1, 1, 2, 2, 2]]], dim=1)


def _inverse_softplus(y: torch.Tensor) -> torch.Tensor:
    return y + torch.log(-torch.expm1(-y))

