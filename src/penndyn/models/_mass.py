"""What models H(q) and g(q) in a ``LagrangianModel``: the paper's networks
(``NetworkMass``) or rigid-body chains on a known kinematic chain (``ChainMass``).

Both give the one small interface ``MassModel``, so that the model asks its mass model
instead of branching on which it is. They are plain objects over the model's own
submodules (``mass_net`` and ``gravity_net``, or ``chain`` and ``gravity_chain``, which
stay where the model folder's weights name them). Every torque here is the virtual
robot's (alpha k tau); states are real unless named virtual.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

import torch
from torch import nn
from torch.nn import functional as F

if TYPE_CHECKING:
    from penndyn.models._lagrangian import LagrangianModel


class MassModel(Protocol):
    """H and g of a Lagrangian model, in the virtual units its loss sees."""

    def virtual_terms(self, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(H qdd, c, g) of the virtual robot, each (B, n)."""

    def virtual_rigid_torque(self, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor
                             ) -> torch.Tensor:
        """H qdd + c + g of the virtual robot (B, n), the fastest way this model has."""

    def virtual_gravity(self, q_virtual: torch.Tensor) -> torch.Tensor:
        """g' at virtual positions q' = q / k."""

    def mass_matrix(self, q: torch.Tensor) -> torch.Tensor:
        """H(q) (kg m^2), (B, n, n)."""

    def mass_parameters(self) -> list[nn.Parameter]:
        """The parameters of H (and of g where one model gives both)."""

    def gravity_parameters(self) -> list[nn.Parameter]:
        """The parameters of TS-PENN's separate g model (empty for lnn and penn)."""

    def physical_parameters(self) -> list[nn.Parameter]:
        """The parameters with physical meaning (link inertias), if any."""


class NetworkMass:
    """H = L L^T from the mass network (three passes for the torque, see
    ``models._lagrangian``) and g from it or from the gravity network, in the virtual
    coordinates."""

    def __init__(self, model: LagrangianModel):
        self.model = model

    def cholesky(self, raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """L (B, n, n) from raw entries, and d diag/d raw (B, n)."""
        m = self.model
        n, c = m.config.dof, m.config
        shifted = raw[:, :n] + c.diagonal_shift
        entries = torch.cat([F.softplus(shifted) + c.diagonal_epsilon, raw[:, n:]], dim=1)
        return (entries @ m._scatter).view(-1, n, n), torch.sigmoid(shifted)

    def _gravity(self, q: torch.Tensor, mass_out: torch.Tensor | None) -> torch.Tensor:
        m = self.model
        if m.gravity_net is not None:
            return m.gravity_net(q)
        if mass_out is None:
            mass_out = m.mass_net(q)
        return mass_out[:, m.n_entries:]

    def virtual_terms(self, q, qd, qdd):
        m = self.model
        n = m.config.dof
        q, qd, qdd = m.to_virtual(q, qd, qdd)
        out, out_dot, slopes = m.mass_net.forward_tangent(q, qd)
        e = m.n_entries
        L, ddiag = self.cholesky(out[:, :e])
        # dL/dt along qd: the diagonal goes through the softplus.
        dentries = torch.cat([ddiag * out_dot[:, :n], out_dot[:, n:e]], dim=1)
        L_dot = (dentries @ m._scatter).view(-1, n, n)
        v = (L * qd.unsqueeze(2)).sum(1)  # L^T qd
        w = (L * qdd.unsqueeze(2)).sum(1)  # L^T qdd
        inertia = (L * w.unsqueeze(1)).sum(2)  # L L^T qdd
        u = (L_dot * qd.unsqueeze(2)).sum(1)  # L_dot^T qd
        h_dot_qd = (L_dot * v.unsqueeze(1)).sum(2) + (L * u.unsqueeze(1)).sum(2)
        # Reverse pass: dT/dL = qd v^T on the lower triangle; diag through the softplus.
        outer = (qd.unsqueeze(2) * v.unsqueeze(1)).reshape(-1, n * n)
        entries_bar = outer @ m._scatter.T
        raw_bar = torch.cat([entries_bar[:, :n] * ddiag, entries_bar[:, n:]], dim=1)
        d_kinetic_dq = m.mass_net.input_gradient(slopes, raw_bar, rows=e)
        coriolis = h_dot_qd - d_kinetic_dq
        return inertia, coriolis, self._gravity(q, out)

    def virtual_rigid_torque(self, q, qd, qdd):
        inertia, coriolis, gravity = self.virtual_terms(q, qd, qdd)
        return inertia + coriolis + gravity

    def virtual_gravity(self, q_virtual):
        m = self.model
        out = None if m.gravity_net is not None else m.mass_net(q_virtual)
        return self._gravity(q_virtual, out)

    def mass_matrix(self, q):
        m = self.model
        (q,) = m.to_virtual(q)
        L, _ = self.cholesky(m.mass_net(q)[:, : m.n_entries])
        h = L @ L.transpose(1, 2)
        if m.scaled:  # H = H' / (alpha k_i k_j)
            return h / m._alpha / (m._k.unsqueeze(1) * m._k.unsqueeze(0))
        return h / m._alpha

    def mass_parameters(self):
        return list(self.model.mass_net.parameters())

    def gravity_parameters(self):
        net = self.model.gravity_net
        return [] if net is None else list(net.parameters())

    def physical_parameters(self):
        return []


class ChainMass:
    """H qdd + c + g from the Newton-Euler recursion over the chain's learned link
    inertias (TS-PENN's g from a second chain), in real coordinates, scaled to the
    virtual robot; and the same through precomputed joint torque regressors."""

    def __init__(self, model: LagrangianModel):
        self.model = model

    @property
    def _gravity_chain(self):
        m = self.model
        return m.chain if m.gravity_chain is None else m.gravity_chain

    def virtual_terms(self, q, qd, qdd):
        m = self.model
        inertia, coriolis, gravity = m.chain.terms(q, qd, qdd)
        if m.gravity_chain is not None:
            gravity = m.gravity_chain.gravity(q)
        return tuple(m.to_virtual_torque(t) for t in (inertia, coriolis, gravity))

    def virtual_rigid_torque(self, q, qd, qdd):
        m = self.model  # one recursion (and g's own for tspenn)
        if m.gravity_chain is None:
            tau = m.chain.torque(q, qd, qdd)
        else:
            tau = m.chain.torque(q, qd, qdd, gravity=False) + m.gravity_chain.gravity(q)
        return m.to_virtual_torque(tau)

    def regressed_rigid_torque(self, qdd, dynamics_regressor, gravity_regressor):
        """``virtual_rigid_torque`` from regressors precomputed at the states."""
        m = self.model
        tau = m.chain.regressed_torque(dynamics_regressor, qdd) + \
            self._gravity_chain.regressed_gravity(gravity_regressor)
        return m.to_virtual_torque(tau)

    def regressed_gravity(self, gravity_regressor):
        """``virtual_gravity`` from ``robots.gravity_regressor`` at the states."""
        return self.model.to_virtual_torque(
            self._gravity_chain.regressed_gravity(gravity_regressor))

    def virtual_gravity(self, q_virtual):
        m = self.model
        q = q_virtual * m._k if m.scaled else q_virtual
        return m.to_virtual_torque(self._gravity_chain.gravity(q))

    def mass_matrix(self, q):
        return self.model.chain.mass_matrix(q)

    def mass_parameters(self):
        return list(self.model.chain.parameters())

    def gravity_parameters(self):
        chain = self.model.gravity_chain
        return [] if chain is None else list(chain.parameters())

    def physical_parameters(self):
        m = self.model
        return [p for c in (m.chain, m.gravity_chain) if c is not None for p in c.parameters()]
