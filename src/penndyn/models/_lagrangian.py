"""Lagrangian models (LNN, PENN, TS-PENN) and their fast torque.

H(q) = L(q) L(q)^T with L lower triangular and diag(L) = softplus(raw + shift) + eps,
so H is positive definite. The torque follows the Euler-Lagrange equation

    tau = H qdd + c + g - f,    c = dH/dt qd - 1/2 d/dq (qd^T H qd)

(minus the friction estimate f of tau_f for PENN and TS-PENN). dH/dt qd needs the
directional derivative of L along qd: one forward-mode pass of the network. With
v = L^T qd, d/dq (1/2 qd^T H qd) is the input gradient of T = 1/2 |v|^2, whose
cotangent with respect to L is qd v^T (lower triangle): one reverse pass. So one torque
costs three network passes whatever the DoF, and dH/dq (B, n, n, n) is never formed.

The networks model a virtual robot: the torque scaled by ``alpha`` and, per joint, a
change of generalized coordinates q = k q' (``joint_scale``), under which
tau' = alpha k tau, H' = alpha K H K, g' = alpha k g, f' = alpha k f. The inputs are
mapped to q' = q / k (and qd, qdd alike), the three passes run in the virtual
coordinates, and the outputs are divided by alpha k. With k = 1 this is the paper's
scalar alpha.

With ``mass_model="chain"`` the networks for L and g give way to ``RigidBodyChain``s
(``models._chain``): H qdd + c + g from the Newton-Euler recursion over learned link
inertias on a known kinematic chain, in real coordinates, scaled by alpha k to the
virtual robot the loss sees; the friction model is the same.
"""

from __future__ import annotations

import torch
from torch import nn

from penndyn.models._chain import RigidBodyChain, chain_length_scale
from penndyn.models._config import ModelConfig, ModelConfigError
from penndyn.models._friction import FrictionHead
from penndyn.models._mass import ChainMass, MassModel, NetworkMass
from penndyn.models._mlp import MLP

LATENT_NAMES = ("inertia", "coriolis", "gravity", "friction", "total")


class LagrangianModel(nn.Module):
    """A PENN-family model; build it with ``LNN``, ``PENN``, ``TSPENN`` or ``build``.

    All methods take tensors of shape (B, dof) in SI units (rad, rad/s, rad/s^2) and
    return N m (or kg m^2 for ``mass_matrix``), in the model's dtype.
    """

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        n = config.dof
        self.n_entries = n * (n + 1) // 2
        shared_g = config.kind in ("lnn", "penn")
        k = torch.ones(n, dtype=torch.float64) if config.joint_scale is None else \
            torch.tensor(config.joint_scale, dtype=torch.float64)
        q_norm = _normalization(k, config.q_mean, config.q_std)
        qd_norm = _normalization(k, None, config.qd_std)
        mass_norm = (None, None)
        if config.mass_input_std is not None:  # one gain for all joints, in virtual units
            mass_norm = _normalization(k, config.q_mean, [
                v * config.mass_input_std for v in (config.joint_scale or (1.0,) * n)])
        self.chain = self.gravity_chain = self.mass_net = self.gravity_net = None
        if config.mass_model == "chain":
            self.chain = _chain(config)
            if not shared_g:  # TS-PENN: g from a chain of its own
                self.gravity_chain = _chain(config)
        else:
            self.mass_net = MLP(n, config.hidden, self.n_entries + (n if shared_g else 0),
                                config.activation, *mass_norm)
            if shared_g:  # g comes out of the mass network
                q_norm = mass_norm
            self.gravity_net = (
                MLP(n, config.gravity_hidden, n, config.activation, *q_norm)
                if config.gravity_hidden else None
            )
        self.friction_net = (
            MLP(n, config.friction_hidden, n, config.activation, *qd_norm)
            if config.friction_hidden else None
        )
        self.friction_head = (FrictionHead(n, k) if config.friction_head != "network"
                              else None)
        self.scaled = config.per_joint_scaled
        self.register_buffer("_k", k.float(), persistent=False)
        # Scatter matrix: L_flat (B, n*n) = entries (B, m) @ P, entries = [diag, lower].
        rows, cols = torch.tril_indices(n, n, -1)
        flat = torch.cat([torch.arange(n) * (n + 1), rows * n + cols])
        scatter = torch.zeros(self.n_entries, n * n)
        scatter[torch.arange(self.n_entries), flat] = 1.0
        self.register_buffer("_scatter", scatter, persistent=False)
        self.register_buffer("_alpha", torch.tensor(float(config.alpha)), persistent=False)
        #: what models H and g (``models._mass``): asked, never branched on
        self.mass: MassModel = (ChainMass(self) if config.mass_model == "chain"
                                else NetworkMass(self))

    # -- pieces ----------------------------------------------------------------------------
    def _virtual_friction(self, qd: torch.Tensor) -> torch.Tensor:
        f = None if self.friction_net is None else self.friction_net(qd)
        if self.friction_head is not None:
            h = self.friction_head(qd)
            f = h if f is None else f + h
        return torch.zeros_like(qd) if f is None else f

    def mass_parameters(self) -> list[nn.Parameter]:
        """The parameters of H (and of g where one model gives both)."""
        return self.mass.mass_parameters()

    def gravity_parameters(self) -> list[nn.Parameter]:
        """The parameters of TS-PENN's separate g model (empty for lnn and penn)."""
        return self.mass.gravity_parameters()

    def physical_parameters(self) -> list[nn.Parameter]:
        """The parameters with physical meaning (the friction head's coefficients, the
        chains' link inertias), which training moves at their own learning rate."""
        return [*(self.friction_head.parameters() if self.friction_head is not None else ()),
                *self.mass.physical_parameters()]

    def friction_parameters(self) -> list[nn.Parameter]:
        """The parameters of f: the friction network's and the structured head's."""
        return [*(self.friction_net.parameters() if self.friction_net is not None else ()),
                *(self.friction_head.parameters() if self.friction_head is not None else ())]

    def friction_law(self) -> dict[str, list[float]] | None:
        """The structured head's friction law in SI units (see ``FrictionHead.physical``);
        None without a head."""
        if self.friction_head is None:
            return None
        return self.friction_head.physical(self.torque_output_scale())

    def to_virtual(self, *states: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """q, qd or qdd in the virtual coordinates (divided by k)."""
        return tuple(x / self._k for x in states) if self.scaled else states

    def _to_real(self, virtual: torch.Tensor) -> torch.Tensor:
        """A virtual torque (B, n) in N m: divided by alpha k."""
        if self.scaled:
            return virtual / self._alpha / self._k
        return virtual / self._alpha

    def _virtual_terms(self, q, qd, qdd):
        """(H qdd, c, g, f) of the virtual robot, each (B, n), from real q, qd, qdd."""
        (qd_virtual,) = self.to_virtual(qd)
        return (*self.mass.virtual_terms(q, qd, qdd), self._virtual_friction(qd_virtual))

    def to_virtual_torque(self, real: torch.Tensor) -> torch.Tensor:
        """alpha k tau of a torque tau (B, n) in N m."""
        return real * self._alpha * (self._k if self.scaled else 1.0)

    # -- public API ------------------------------------------------------------------------
    def torque(self, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor) -> torch.Tensor:
        """Motor torque tau_m = H qdd + c + g - f (N m)."""
        return self._to_real(self.virtual_torque(q, qd, qdd))

    def virtual_torque(self, q, qd, qdd) -> torch.Tensor:
        """alpha k tau_m, what the networks are trained on (q, qd, qdd real)."""
        (qd_virtual,) = self.to_virtual(qd)
        return self.mass.virtual_rigid_torque(q, qd, qdd) - self._virtual_friction(qd_virtual)

    def regressed_virtual_torque(self, qd, qdd, dynamics_regressor, gravity_regressor
                                 ) -> torch.Tensor:
        """``virtual_torque`` of a chain model from regressors precomputed at the states
        (``robots.torque_regressor`` without gravity, ``robots.gravity_regressor``): the
        same torque, matrix products instead of the Newton-Euler recursion."""
        (qd_virtual,) = self.to_virtual(qd)
        return self._chain_mass().regressed_rigid_torque(
            qdd, dynamics_regressor, gravity_regressor) - self._virtual_friction(qd_virtual)

    def regressed_virtual_gravity(self, gravity_regressor) -> torch.Tensor:
        """``virtual_gravity`` of a chain model from ``robots.gravity_regressor``."""
        return self._chain_mass().regressed_gravity(gravity_regressor)

    def _chain_mass(self) -> ChainMass:
        if not isinstance(self.mass, ChainMass):
            raise ModelConfigError("regressors are the chain mass model's; this model's "
                                   "mass model is the network")
        return self.mass

    def latents(self, q, qd, qdd) -> dict[str, torch.Tensor]:
        """inertia (H qdd), coriolis (c), gravity (g), friction (estimate of tau_f) and
        total (tau_m), each (B, n) in N m."""
        terms = [self._to_real(t) for t in self._virtual_terms(q, qd, qdd)]
        total = terms[0] + terms[1] + terms[2] - terms[3]
        return dict(zip(LATENT_NAMES, (*terms, total), strict=True))

    def mass_matrix(self, q: torch.Tensor) -> torch.Tensor:
        """H(q) (kg m^2), (B, n, n), symmetric positive definite."""
        return self.mass.mass_matrix(q)

    def gravity(self, q: torch.Tensor) -> torch.Tensor:
        """g(q) (N m)."""
        (q,) = self.to_virtual(q)
        return self._to_real(self.virtual_gravity(q))

    def virtual_gravity(self, q_virtual: torch.Tensor) -> torch.Tensor:
        """g' = alpha k g at virtual positions q' = q / k, what TS-PENN's step 1 fits."""
        return self.mass.virtual_gravity(q_virtual)

    def friction(self, qd: torch.Tensor) -> torch.Tensor:
        """The friction estimate f(qd) of tau_f (N m); zero for LNN."""
        (qd,) = self.to_virtual(qd)
        return self._to_real(self._virtual_friction(qd))

    # -- what export needs -----------------------------------------------------------------
    def joint_input_scale(self) -> torch.Tensor:
        """1 / k (n,), float64: q' = q * this, and qd, qdd alike."""
        return 1.0 / self._k.double()

    def torque_output_scale(self) -> torch.Tensor:
        """1 / (alpha k) (n,), float64: tau = tau' * this."""
        return 1.0 / (float(self._alpha) * self._k.double())

    def extra_repr(self) -> str:
        c = self.config
        return f"kind={c.kind}, dof={c.dof}, alpha={c.alpha:g}, mass_model={c.mass_model}"


def require_network(model: LagrangianModel, what: str) -> None:
    """Refuse ``what`` (an export that reads the networks' weights) for a chain model."""
    if model.config.mass_model != "network":
        raise ModelConfigError(
            f"{what} handles the network mass model only; this model's mass model is the "
            f"{model.config.mass_model} (train with --mass-model network to export it)")


def _chain(config: ModelConfig) -> RigidBodyChain:
    """A chain of the configuration's kinematics; without a chain_scale, m0 = 1 kg and
    l0 the mean joint offset."""
    mass, length = config.chain_scale or (1.0, chain_length_scale(config.kinematics))
    return RigidBodyChain(config.kinematics, config.gravity_vector, mass, length)


def _normalization(k: torch.Tensor, mean, std) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """(gain, offset) that map a virtual input x' = x / k to (x - mean) / std."""
    if std is None:
        return None, None
    std = torch.tensor(std, dtype=torch.float64)
    mean = torch.zeros_like(std) if mean is None else torch.tensor(mean, dtype=torch.float64)
    return k / std, -mean / std


def build(config: ModelConfig) -> LagrangianModel:
    """The model a configuration describes, freshly initialised (float32)."""
    return LagrangianModel(config)


def LNN(dof: int, hidden=(64, 64, 64, 64), alpha: float = 1.0, **kw) -> LagrangianModel:
    """Deep Lagrangian Network: one MLP q -> (L, g), no friction."""
    return build(ModelConfig("lnn", dof, tuple(hidden), alpha=alpha, **kw))


def PENN(dof: int, hidden=(64, 64, 64, 64), friction_hidden=None, alpha: float = 1.0,
         **kw) -> LagrangianModel:
    """LNN with torque scaling alpha and a friction model f(qd), trained jointly: the
    structured head, or the paper's friction MLP when ``friction_hidden`` is given."""
    return build(ModelConfig("penn", dof, tuple(hidden), alpha=alpha,
                             friction_hidden=None if friction_hidden is None
                             else tuple(friction_hidden), **kw))


def TSPENN(dof: int, hidden=(64, 64, 64, 64), gravity_hidden=(32, 32, 32, 32),
           friction_hidden=None, alpha: float = 1.0, **kw) -> LagrangianModel:
    """Networks for L and g and a friction model f (the structured head, or an MLP when
    ``friction_hidden`` is given), trained in two steps (g first on static samples)."""
    return build(ModelConfig("tspenn", dof, tuple(hidden), tuple(gravity_hidden),
                             None if friction_hidden is None else tuple(friction_hidden),
                             alpha=alpha, **kw))
