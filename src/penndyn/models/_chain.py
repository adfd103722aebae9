"""A rigid-body mass model for arms whose kinematics are known (the chain mass model).

Where a generic network has to learn how H(q) depends on every joint angle, this one
takes the chain's joint placements and axes (``robots.kinematic_chain``) and learns only
what a URDF's kinematics leave open: each link's inertial parameters and each joint's
reflected rotor inertia (armature). H(q), c(q, qd) and g(q) then come out of the
recursive Newton-Euler algorithm, so they are a rigid body's by construction, on any
pose, inside the training data's range or outside it.

Each link's parameters are its 4 x 4 pseudo-inertia J = [[Sigma, h], [h^T, m]] with
Sigma = 1/2 tr(I) 1 - I (I about the link frame's origin, h = m c), written J = U U^T
with U upper triangular: every U is a physically consistent body (mass >= 0, inertia
positive semi-definite, triangle inequalities held: Wensing, Kim and Slotine 2017), and
Adam moves U's ten entries, scaled by a mass m0 (kg) and a length l0 (m). The armature
is (softplus(raw) + epsilon) m0 l0^2, which keeps H definite.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

#: U at the start: mass m0 at each joint's origin, a small sphere's inertia.
_START = (0.3, 0.3, 0.3, 1.0)
#: theta's entries (m, m c, I_xx, I_xy, I_yy, I_xz, I_yz, I_zz) as sums of J's entries
#: (row-major index into the 4 x 4 pseudo-inertia, sign): I = tr(Sigma) 1 - Sigma.
_THETA_TERMS = (((15, 1.0),), ((3, 1.0),), ((7, 1.0),), ((11, 1.0),),
                ((5, 1.0), (10, 1.0)), ((1, -1.0),), ((0, 1.0), (10, 1.0)), ((2, -1.0),),
                ((6, -1.0),), ((0, 1.0), (5, 1.0)))
#: The entries of vec(J) that gravity reaches: m and m c.
_GRAVITY_ENTRIES = (15, 3, 7, 11)


def _hat(v: torch.Tensor) -> torch.Tensor:
    """[v]x (..., 3, 3) of v (..., 3)."""
    z = torch.zeros_like(v[..., 0])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return torch.stack([z, -w, y, w, z, -x, -y, x, z], dim=-1).view(*v.shape[:-1], 3, 3)


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a x b for a, b (..., 3) of the same shape (cheaper than ``linalg.cross`` here)."""
    ax, ay, az = a.unbind(-1)
    bx, by, bz = b.unbind(-1)
    return torch.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], dim=-1)


def _into_child(r: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """R^T x for R (B, 3, 3) and x (C, B, 3): x^T R as a batched row-vector product."""
    return (x.unsqueeze(-2) @ r).squeeze(-2)


def _into_parent(r: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """R x for R (B, 3, 3) and x (C, B, 3)."""
    return (x.unsqueeze(-2) @ r.transpose(-1, -2)).squeeze(-2)


def chain_length_scale(rows) -> float:
    """l0 (m) of a chain's kinematic rows: the mean joint offset, at least 5 cm."""
    offsets = [math.dist(row[9:12], (0.0, 0.0, 0.0)) for row in rows]
    return max(sum(offsets) / len(offsets), 0.05)


class RigidBodyChain(nn.Module):
    """Learned link inertias on a known serial chain of revolute joints.

    rows: one row per joint (R0 row-major, p in m, axis), see
    ``robots.kinematic_chain``; gravity: the base's gravity acceleration (m/s^2);
    mass_scale m0 (kg) and length_scale l0 (m): the size of the parameters at the start.
    """

    def __init__(self, rows, gravity, mass_scale: float, length_scale: float,
                 epsilon: float = 1e-6):
        super().__init__()
        kin = torch.tensor(rows, dtype=torch.float64)
        n = kin.shape[0]
        rot0, axis = kin[:, :9].reshape(n, 3, 3), kin[:, 12:15]
        k = _hat(axis)
        self.dof, self.epsilon = n, float(epsilon)
        # a x b = a @ hat(b) for a row vector a: the constant vectors' cross products
        for name, value in (("_rot0", rot0), ("_rot0_k", rot0 @ k), ("_rot0_k2", rot0 @ k @ k),
                            ("_p", kin[:, 9:12]), ("_p_hat", _hat(kin[:, 9:12])),
                            ("_axis", axis), ("_axis_hat", k),
                            ("_gravity", torch.tensor(gravity, dtype=torch.float64))):
            self.register_buffer(name, value.float(), persistent=False)
        # U's upper triangle, row by row (plain lists: the model may be built on "meta")
        self._u_rows = [i for i in range(4) for _ in range(i, 4)]
        self._u_cols = [j for i in range(4) for j in range(i, 4)]
        scale = torch.tensor([length_scale] * 3 + [1.0], dtype=torch.float64) * mass_scale ** 0.5
        self.register_buffer("_u_scale", scale.float(), persistent=False)
        self.register_buffer("_armature_scale", torch.tensor(mass_scale * length_scale ** 2),
                             persistent=False)
        # factor (n, 10) @ _u_map = U (n, 16, row-major) with the scale applied, and
        # vec(J) (n, 16) @ _theta_map = theta (n, 10) (I = tr(Sigma) 1 - Sigma): the
        # regressor's parameters in a few products, what a training step through
        # precomputed regressors spends its time on.
        u_map = torch.zeros(10, 16, dtype=torch.float64)
        for e, (i, j) in enumerate(zip(self._u_rows, self._u_cols, strict=True)):
            u_map[e, 4 * i + j] = scale[i]  # U row i scaled, as in pseudo_inertia
        theta_map = torch.zeros(16, 10, dtype=torch.float64)
        for column, terms in enumerate(_THETA_TERMS):
            for flat, sign in terms:
                theta_map[flat, column] = sign
        self.register_buffer("_u_map", u_map.float(), persistent=False)
        self.register_buffer("_theta_map", theta_map.float(), persistent=False)
        start = [_START[i] if i == j else 0.0 for i, j in zip(self._u_rows, self._u_cols,
                                                              strict=True)]
        self.factor = nn.Parameter(torch.tensor([start] * n))  # (n, 10): U's upper triangle
        self.armature_raw = nn.Parameter(torch.full((n,), -4.0))

    # -- parameters in SI units ----------------------------------------------------------
    def pseudo_inertia(self) -> torch.Tensor:
        """J (n, 4, 4) of every link, kg m^2 / kg m / kg."""
        u = self.factor.new_zeros(self.dof, 4, 4)
        u[:, self._u_rows, self._u_cols] = self.factor
        u = u * self._u_scale.unsqueeze(1)
        return u @ u.transpose(1, 2)

    def inertias(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(m (n,) kg, h = m c (n, 3) kg m, I about the frame origin (n, 3, 3) kg m^2)."""
        j = self.pseudo_inertia()
        sigma = j[:, :3, :3]
        trace = sigma.diagonal(dim1=1, dim2=2).sum(1)
        eye = torch.eye(3, dtype=j.dtype, device=j.device)
        return j[:, 3, 3], j[:, :3, 3], trace[:, None, None] * eye - sigma

    def parameter_vector(self) -> torch.Tensor:
        """theta (10 n,): each link's m, m c, I about the origin (xx, xy, yy, xz, yz, zz),
        the layout of ``robots.inertial_parameters`` and of the columns of Pinocchio's
        joint torque regressor Y, so that Y theta + armature qdd is ``torque``."""
        return (self._pseudo_inertia_rows() @ self._theta_map).reshape(-1)

    def _pseudo_inertia_rows(self) -> torch.Tensor:
        """vec(J) (n, 16), row-major: ``pseudo_inertia`` in three products."""
        u = (self.factor @ self._u_map).view(self.dof, 4, 4)
        return (u @ u.transpose(1, 2)).reshape(self.dof, 16)

    def regressed_torque(self, regressor: torch.Tensor, qdd: torch.Tensor) -> torch.Tensor:
        """Y theta + armature qdd (B, n) N m, for a regressor Y (B, n, 10 n) precomputed
        at the samples' states (``robots.torque_regressor``)."""
        return regressor @ self.parameter_vector() + self.armature() * qdd

    def regressed_gravity(self, regressor: torch.Tensor) -> torch.Tensor:
        """g (B, n) N m for a gravity regressor Yg (B, n, 4 n) precomputed at the
        samples' positions (``robots.gravity_regressor``: masses and first moments)."""
        return regressor @ self._pseudo_inertia_rows()[:, _GRAVITY_ENTRIES].reshape(-1)

    def armature(self) -> torch.Tensor:
        """Reflected rotor inertia per joint (n,), kg m^2."""
        return (F.softplus(self.armature_raw) + self.epsilon) * self._armature_scale

    def _floor(self) -> float:
        return self.epsilon * float(self._armature_scale)

    def set_inertial_parameters(self, params, armature=None) -> None:
        """Set the links to ``params`` (n, 10): m, m c, I about the origin (xx, xy, yy,
        xz, yz, zz), the layout of ``robots.inertial_parameters``; ``armature`` (n,)
        kg m^2 (at least epsilon m0 l0^2), None: unchanged. The pseudo-inertia must be definite."""
        p = torch.as_tensor(params, dtype=torch.float64)
        inertia = torch.stack([p[:, 4], p[:, 5], p[:, 7], p[:, 5], p[:, 6], p[:, 8],
                               p[:, 7], p[:, 8], p[:, 9]], dim=1).view(-1, 3, 3)
        trace = inertia.diagonal(dim1=1, dim2=2).sum(1)
        j = torch.zeros(self.dof, 4, 4, dtype=torch.float64)
        j[:, :3, :3] = 0.5 * trace[:, None, None] * torch.eye(3, dtype=torch.float64) - inertia
        j[:, :3, 3] = j[:, 3, :3] = p[:, 1:4]
        j[:, 3, 3] = p[:, 0]
        # J = U U^T with U upper triangular: the Cholesky factor of J reversed.
        flip = torch.arange(3, -1, -1)
        lower = torch.linalg.cholesky(j[:, flip][:, :, flip])
        u = lower[:, flip][:, :, flip] / self._u_scale.double().unsqueeze(1)
        with torch.no_grad():
            self.factor.copy_(u[:, self._u_rows, self._u_cols])
            if armature is not None:
                a = torch.as_tensor(armature, dtype=torch.float64) - self._floor()
                x = (a / self._armature_scale.double()).clamp_min(1e-12)
                self.armature_raw.copy_(x + torch.log(-torch.expm1(-x)))  # softplus^-1

    def kinematic_rows(self) -> tuple[list[list[float]], list[float]]:
        """(rows, gravity) as the model holds them (its buffers' values, which may be
        rounded from the rows it was built from), in ``robots.kinematic_chain``'s layout."""
        parts = (self._rot0.reshape(self.dof, 9), self._p, self._axis)
        rows = torch.cat([t.double() for t in parts], dim=1).tolist()
        return rows, self._gravity.double().tolist()

    def link_constants(self) -> torch.Tensor:
        """Per link, float64 (n, 47): R0, R0 [a]x, R0 [a]x^2 (row-major), p, a, m, m c,
        I about the origin (row-major), armature: what the C recursion ``pd_rnea`` reads."""
        with torch.no_grad():
            mass, first, inertia = (t.double() for t in self.inertias())
            parts = [self._rot0, self._rot0_k, self._rot0_k2, self._p, self._axis]
            return torch.cat([*(t.double().reshape(self.dof, -1) for t in parts),
                              mass[:, None], first, inertia.reshape(self.dof, 9),
                              self.armature().double()[:, None]], dim=1)

    # -- dynamics ------------------------------------------------------------------------
    def _rotations(self, q: torch.Tensor) -> torch.Tensor:
        """R_i = R0_i Rot(a_i, q_i) (B, n, 3, 3): link i's axes in link i - 1's frame."""
        s, c = torch.sin(q)[..., None, None], (1.0 - torch.cos(q))[..., None, None]
        return self._rot0 + s * self._rot0_k + c * self._rot0_k2

    def rnea(self, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor,
             base_acceleration: torch.Tensor) -> torch.Tensor:
        """Joint torques (C, B, n) N m of C motions at once: q (B, n) and qd, qdd
        (C, B, n); ``base_acceleration`` (C, 3) is -gravity where gravity acts, else 0."""
        mass, first, inertia = self.inertias()
        rot = self._rotations(q)
        channels, batch = qd.shape[0], q.shape[0]
        w = q.new_zeros(channels, batch, 3)
        wd = q.new_zeros(channels, batch, 3)
        acc = base_acceleration[:, None, :].expand(channels, batch, 3)
        forces, moments = [], []
        h_hat = _hat(first)
        for i in range(self.dof):
            r, p_hat, axis = rot[:, i], self._p_hat[i], self._axis[i]
            acc = acc + wd @ p_hat + _cross(w, w @ p_hat)
            acc = _into_child(r, acc)  # R^T: into link i's frame
            w_in = _into_child(r, w)
            w = w_in + qd[..., i, None] * axis
            wd = _into_child(r, wd) + qdd[..., i, None] * axis \
                + qd[..., i, None] * (w_in @ self._axis_hat[i])
            forces.append(mass[i] * acc + wd @ h_hat[i] + _cross(w, w @ h_hat[i]))
            moments.append(wd @ inertia[i].T + _cross(w, w @ inertia[i].T)
                           - acc @ h_hat[i])
        tau = []
        f_tot = n_tot = None
        for i in reversed(range(self.dof)):
            f_i, n_i = forces[i], moments[i]
            if f_tot is not None:  # the child's wrench, about this link's origin
                r = rot[:, i + 1]
                f_child = _into_parent(r, f_tot)
                n_i = n_i + _into_parent(r, n_tot) - f_child @ self._p_hat[i + 1]
                f_i = f_i + f_child
            f_tot, n_tot = f_i, n_i
            tau.append(n_i @ self._axis[i])
        return torch.stack(tau[::-1], dim=-1) + self.armature() * qdd

    def _gravity_channel(self, like: torch.Tensor, on: bool) -> torch.Tensor:
        g = self._gravity.to(like.dtype)
        return (-g if on else torch.zeros_like(g)).unsqueeze(0)

    def torque(self, q, qd, qdd, gravity: bool = True) -> torch.Tensor:
        """H qdd + c + g (B, n), N m (without g if not ``gravity``)."""
        return self.rnea(q, qd[None], qdd[None], self._gravity_channel(q, gravity))[0]

    def terms(self, q, qd, qdd) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(H qdd, c, g), each (B, n) N m, in one recursion of three channels."""
        zero = torch.zeros_like(qd)
        base = torch.cat([self._gravity_channel(q, False), self._gravity_channel(q, False),
                          self._gravity_channel(q, True)])
        out = self.rnea(q, torch.stack([zero, qd, zero]), torch.stack([qdd, zero, zero]), base)
        return out[0], out[1], out[2]

    def gravity(self, q: torch.Tensor) -> torch.Tensor:
        """g(q) (B, n), N m."""
        zero = torch.zeros_like(q)[None]
        return self.rnea(q, zero, zero, self._gravity_channel(q, True))[0]

    def mass_matrix(self, q: torch.Tensor) -> torch.Tensor:
        """H(q) (B, n, n), kg m^2: column j is the torque of qdd = e_j."""
        n, batch = self.dof, q.shape[0]
        eye = torch.eye(n, dtype=q.dtype, device=q.device)
        qdd = eye[:, None, :].expand(n, batch, n)
        out = self.rnea(q, torch.zeros_like(qdd), qdd,
                        self._gravity_channel(q, False).expand(n, 3))
        return out.permute(1, 2, 0)
