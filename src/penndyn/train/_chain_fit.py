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

from dataclasses import dataclass

import torch

#: Ridge weight in units of each column's own squared norm, that norm taken at least
#: RIDGE_FLOOR times the mean column's.
RIDGE = 1e-9
RIDGE_FLOOR = 1e-6
#: Smallest eigenvalue of a projected pseudo-inertia, in units of m0 l0^2.
FLOOR = 1e-6
#: Null directions of the normal equations (eigenvalues under this, relative to the
#: largest, in column-normalized units) along which ``_feasible`` moves the solution,
#: and its rounds of alternating projections.
NULL_TOLERANCE = 1e-9
FEASIBLE_ROUNDS = 500
#: Samples per chunk of the normal equations.
CHUNK = 8192
#: Coulomb speeds vc (rad/s) the start tries beside the head's own, all joints alike: the
#: one whose least squares fits best is kept (tanh(qd / vc) is the friction's one
#: nonlinearity that L-BFGS moves slowly, a round of 20 iterations at a time).
COULOMB_VELOCITY_GRID = (0.001, 0.002, 0.005, 0.02, 0.05)


@dataclass
class NormalEquations:
    """The phase's training loss with the friction head's speeds held, as a quadratic
    in x (``_current``'s layout): (gram, right) of the chunked products, ``at`` a point
    and the mean squared loss ``value`` there (virtual N m^2), over ``count`` entries."""

    gram: torch.Tensor
    right: torch.Tensor
    at: torch.Tensor
    value: float
    count: int
    own_gravity: bool

    def loss(self, model) -> torch.Tensor:
        """The phase's mean squared torque loss at the model's parameters, exact for the
        held speeds (float64, differentiable): f(z) = f(a) + 2 (G a - r)^T d + d^T G d,
        d = z - a, which needs no sum of squared targets (no cancellation)."""
        head = model.friction_head
        coefficients = head.coefficients(torch.float64) if head is not None else None
        d = _current(model, coefficients, self.own_gravity) - self.at
        slope = self.gram @ self.at - self.right
        return self.value + (2 * slope @ d + d @ (self.gram @ d)) / self.count


def warm_start(model, train: tuple[torch.Tensor, ...], frozen_gravity: bool,
               anchored: bool = False, weights: tuple[float, ...] | None = None
               ) -> NormalEquations | None:
    """Set ``model``'s chain (and friction head) to the consistent least-squares fit of the
    regressed batch ``train`` = (q, qd, qdd, tau', Y without gravity, Yg) (see
    ``_train._PhaseTensors``); with ``frozen_gravity`` (TS-PENN's step 2) the gravity
    chain's g is held and only the chain's dynamics and the friction are fitted. TS-PENN's
    step 3 (two chains, g free) is fitted whole, the gravity chain's masses and first
    moments beside the rest, unless it is ``anchored`` (a gravity loss on static samples
    besides the torque's, which the least squares does not see): then nothing is set.
    ``weights``: the loss's weight per joint (each joint's rows scaled by its root).
    Returns the phase's loss as the quadratic it solved (for the Coulomb speed it chose),
    None where it set nothing."""
    chain = model.chain
    n = chain.dof
    head = model.friction_head
    if model.friction_net is not None:  # a network's friction is not linear in anything
        return None
    qd, qdd, tau, y_dyn, y_grav = (t.double() for t in train[1:])
    scale = (1.0 / model.torque_output_scale()).double()  # S = alpha k (n,)
    root = None if weights is None else torch.tensor(weights, dtype=torch.float64).sqrt()
    separate = model.gravity_chain is not None
    own_gravity = separate and not frozen_gravity  # the gravity chain's columns too
    if own_gravity and anchored:
        return None
    with torch.no_grad():
        held = None
        if separate and frozen_gravity:
            held = model.gravity_chain.regressed_gravity(
                y_grav.to(next(model.parameters()).dtype)).double()
        coefficients = head.coefficients(torch.float64) if head is not None else None
        x0 = _current(model, coefficients, own_gravity)
    target = tau if held is None else tau - scale * held
    candidates = [None] if head is None else [
        coefficients["coulomb_velocity"],
        *(torch.full((n,), v, dtype=torch.float64) for v in COULOMB_VELOCITY_GRID)]
    best = None
    for vc in candidates:
        gram, right = _normal_equations(y_dyn, y_grav, qd, qdd, target, scale, separate,
                                        vc, coefficients, own_gravity, root)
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
            best = (loss, x, vc, gram, right)
    if best is None:
        return None
    _, x, vc, gram, right = best
    count = target.numel()
    fit = NormalEquations(gram, right, x, _squared_residual(
        x, y_dyn, y_grav, qd, qdd, target, scale, separate, vc, coefficients,
        own_gravity, root) / count, count, own_gravity)
    x = _feasible(x, gram, n, FLOOR * float(chain._armature_scale), 2 * chain._floor())
    if vc is not None:
        coefficients = {**coefficients, "coulomb_velocity": vc}
        with torch.no_grad():
            head.log_coulomb_velocity.copy_(torch.log(vc))
    _set(model, x, coefficients, own_gravity)
    return fit


def _feasible(x: torch.Tensor, gram: torch.Tensor, n: int, floor: float,
              armature_floor: float) -> torch.Tensor:
    """x moved, without changing the fit, toward parameters the chain can hold: the
    least-squares solution is unique only along the combinations the data excite; along
    the others (the gram's null directions, eigenvalues under ``NULL_TOLERANCE`` of the
    largest in column-normalized units) it sits at the ridge's pull, often where a
    link's pseudo-inertia is indefinite, and the projection onto consistent links then
    changes what the data did fix (robot-7dof's step 2: a mean squared loss of 2.7e-4
    became 2.5). Alternating projections between the consistent set (J >= floor 1,
    armatures >= their floor) and the solutions of the same fit find a point of both
    where there is one (TS-PENN's step 3 on robot-7dof: the sum of squares' increase
    from 21 to 0.0015 in 200 rounds); the consistent point of least increase is kept
    (step 2 there, whose g is held biased, has no such point: x's own projection)."""
    columns = 11 * n
    norms = gram.diagonal().clamp_min(RIDGE_FLOOR * float(gram.diagonal().mean())).sqrt()
    values, vectors = torch.linalg.eigh(gram / norms[:, None] / norms[None, :])
    null = vectors[:, values < NULL_TOLERANCE * float(values.max())]
    if null.shape[1] == 0:
        return x
    basis, _ = torch.linalg.qr(null / norms[:, None])  # orthonormal, in x's units

    def consistent(y: torch.Tensor) -> torch.Tensor:
        y = y.clone()
        y[:10 * n] = _consistent(y[:10 * n].reshape(n, 10), floor).reshape(-1)
        y[10 * n:columns] = y[10 * n:columns].clamp_min(armature_floor)
        return y

    def increase(z: torch.Tensor) -> float:  # of the fit's sum of squares
        d = z - x
        return float(d @ gram @ d)

    best = consistent(x)
    best_increase = increase(best)
    y = x
    for _ in range(FEASIBLE_ROUNDS):
        held = consistent(y)
        y = x + basis @ (basis.T @ (held - x))
        value = increase(held)
        if value < best_increase:
            best, best_increase = held, value
        if float((held - y).norm()) <= 1e-12 * float(x.norm()):
            break
    return best


def _normal_equations(y_dyn, y_grav, qd, qdd, target, scale, separate, vc, coefficients,
                      own_gravity=False, root=None):
    """(A^T A, A^T b) of the linear problem, accumulated over chunks of samples; columns:
    the chain's theta (10 n), its armatures (n), with ``own_gravity`` the gravity chain's
    masses and first moments (4 n), with ``vc`` the friction coefficients (4 n)."""
    gram = right = None
    for a, b in _design(y_dyn, y_grav, qd, qdd, target, scale, separate, vc, coefficients,
                        own_gravity, root):
        if gram is None:
            gram = torch.zeros(a.shape[1], a.shape[1], dtype=torch.float64)
            right = torch.zeros(a.shape[1], dtype=torch.float64)
        gram += a.T @ a
        right += a.T @ b
    return gram, right


def _squared_residual(x, *design) -> float:
    """sum (A x - b)^2 over the chunks of ``_design(*design)``, without cancellation."""
    return sum(float(torch.square(a @ x - b).sum()) for a, b in _design(*design))


def _design(y_dyn, y_grav, qd, qdd, target, scale, separate, vc, coefficients,
            own_gravity=False, root=None):
    """The linear problem's (A, b) in chunks of ``CHUNK`` samples (``_normal_equations``'
    columns), each joint's rows times ``root`` (the root of its loss weight) if given."""
    n = qd.shape[1]
    columns = 11 * n + (4 * n if own_gravity else 0) + (4 * n if vc is not None else 0)
    gravity_index = _gravity_index(n)
    for start in range(0, len(target), CHUNK):
        part = slice(start, start + CHUNK)
        rows = y_dyn[part].clone()
        if not separate:  # PENN: g from the same chain
            rows[:, :, gravity_index] += y_grav[part]
        blocks = [rows * scale[:, None], torch.diag_embed(qdd[part] * scale)]
        if own_gravity:
            blocks.append(y_grav[part] * scale[:, None])
        if vc is not None:
            v = qd[part]
            s = torch.tanh(v / vc)
            e = torch.exp(-(v / coefficients["stribeck_velocity"]) ** 2)
            blocks += [torch.diag_embed(f) for f in (v, s, s * s, e * s)]
        a, b = torch.cat(blocks, dim=2), target[part]
        if root is not None:
            a, b = a * root[:, None], b * root
        yield a.reshape(-1, columns), b.reshape(-1)


def _gravity_index(n: int) -> torch.Tensor:
    """Positions of the links' masses and first moments in theta (10 n,)."""
    return (10 * torch.arange(n)[:, None] + torch.arange(4)).reshape(-1)


def _current(model, coefficients, own_gravity=False) -> torch.Tensor:
    """x0: the model's theta, armatures, (gravity chain's masses and first moments,)
    friction coefficients, float64."""
    chain = model.chain
    parts = [chain.parameter_vector().double(), chain.armature().double()]
    if own_gravity:
        theta = model.gravity_chain.parameter_vector().double()
        parts.append(theta[_gravity_index(chain.dof)])
    if coefficients is not None:
        parts += [coefficients[k] for k in ("viscous", "coulomb", "asymmetry", "stribeck")]
    return torch.cat(parts)


def _set(model, x: torch.Tensor, coefficients, own_gravity=False) -> None:
    chain = model.chain
    n = chain.dof
    theta = x[:10 * n].reshape(n, 10)
    floor = FLOOR * float(chain._armature_scale)
    with torch.no_grad():
        chain.set_inertial_parameters(_consistent(theta, floor),
                                      x[10 * n:11 * n].clamp_min(2 * chain._floor()))
        rest = x[11 * n:]
        if own_gravity:
            model.gravity_chain.set_inertial_parameters(
                _consistent(_with_inertia(rest[:4 * n].reshape(n, 4), floor), floor))
            rest = rest[4 * n:]
        if coefficients is None:
            return
        head = model.friction_head
        viscous, coulomb, asymmetry, stribeck = rest.reshape(4, n)
        tiny = 1e-9 * max(1.0, float(rest.abs().max()))
        coulomb = coulomb.clamp_min(tiny)
        head.raw_viscous.copy_(_inverse_softplus(viscous.clamp_min(tiny)))
        head.raw_coulomb.copy_(_inverse_softplus(coulomb))
        head.raw_stribeck.copy_(_inverse_softplus(stribeck.clamp_min(tiny)))
        head.asymmetry.copy_(torch.atanh((asymmetry / coulomb).clamp(-0.99, 0.99)))


def _with_inertia(gravity: torch.Tensor, floor: float) -> torch.Tensor:
    """theta (n, 10) of links with masses and first moments ``gravity`` (n, 4) and the
    smallest inertia that keeps them consistent: Sigma = h h^T / m + floor 1 (the
    gravity chain's inertias act on nothing)."""
    m = gravity[:, 0].clamp_min(floor)
    h = gravity[:, 1:4]
    sigma = h[:, :, None] * h[:, None, :] / m[:, None, None] + floor * torch.eye(
        3, dtype=torch.float64)
    inertia = sigma.diagonal(dim1=1, dim2=2).sum(1)[:, None, None] * torch.eye(
        3, dtype=torch.float64) - sigma
    return torch.cat([m[:, None], h, inertia[:, [0, 0, 1, 0, 1, 2], [0, 1, 1, 2, 2, 2]]],
                     dim=1)


def _pseudo_inertia(theta: torch.Tensor) -> torch.Tensor:
    """J (n, 4, 4) of links theta (n, 10): m, m c, I about the origin (xx, xy, yy, xz,
    yz, zz)."""
    m, h = theta[:, 0], theta[:, 1:4]
    xx, xy, yy, xz, yz, zz = theta[:, 4:].unbind(1)
    inertia = torch.stack([xx, xy, xz, xy, yy, yz, xz, yz, zz], dim=1).view(-1, 3, 3)
    trace = inertia.diagonal(dim1=1, dim2=2).sum(1)
    j = torch.zeros(len(theta), 4, 4, dtype=torch.float64)
    j[:, :3, :3] = 0.5 * trace[:, None, None] * torch.eye(3, dtype=torch.float64) - inertia
    j[:, :3, 3] = j[:, 3, :3] = h
    j[:, 3, 3] = m
    return j


def _consistent(theta: torch.Tensor, floor: float) -> torch.Tensor:
    """theta (n, 10) with each link's pseudo-inertia projected onto J >= floor 1."""
    values, vectors = torch.linalg.eigh(_pseudo_inertia(theta))
    j = vectors @ torch.diag_embed(values.clamp_min(floor)) @ vectors.transpose(1, 2)
    sigma = j[:, :3, :3]
    inertia = sigma.diagonal(dim1=1, dim2=2).sum(1)[:, None, None] * torch.eye(
        3, dtype=torch.float64) - sigma
    return torch.cat([j[:, 3, 3, None], j[:, :3, 3], inertia[:, [0, 0, 1, 0, 1, 2],
                                                             [0, 1, 1, 2, 2, 2]]], dim=1)


def _inverse_softplus(y: torch.Tensor) -> torch.Tensor:
    return y + torch.log(-torch.expm1(-y))

