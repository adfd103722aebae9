"""A float64 numpy snapshot of a model's torque: the low-latency path for control loops.

The same arithmetic as ``LagrangianModel.virtual_torque`` (see that module), with numpy
instead of torch: for one state the per-call overhead of numpy is a fraction of
torch's, which is what a controller calling the model every millisecond pays.
"""

from __future__ import annotations

import math

import numpy as np

from penndyn._checks import states
from penndyn.errors import DataError
from penndyn.models._lagrangian import LagrangianModel, require_network


def _layers(net) -> list[tuple[np.ndarray, np.ndarray]]:
    """(W^T, b) per layer (input normalization folded in), W^T stored contiguous so that
    ``x @ W^T`` is one BLAS call."""
    return [(np.ascontiguousarray(w.numpy().T), b.numpy().copy())
            for w, b in net.folded_layers()]


def _softplus(a: np.ndarray) -> np.ndarray:
    return np.logaddexp(0.0, a)


def activation_and_slope(name: str, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The hidden layers' activation ``name`` (``ACTIVATIONS``) at ``a`` and its
    derivative, in numpy (the torch twin is ``MLP._act``)."""
    if name == "tanh":
        z = np.tanh(a)
        return z, 1.0 - z * z
    return _softplus(a), 0.5 * (1.0 + np.tanh(0.5 * a))  # sigmoid, overflow-free


def friction_head(c: dict[str, np.ndarray], qd: np.ndarray) -> np.ndarray:
    """The structured friction head on virtual speeds qd' with the constants of
    ``FrictionHead.virtual_constants``: -(fv qd' + (fc + fa s + fs e) s)."""
    s = np.tanh(qd * c["ivc"])
    x = qd * c["ivs"]
    return -(c["fv"] * qd + (c["fc"] + c["fa"] * s + c["fs"] * np.exp(-(x * x))) * s)


class NumpyTorque:
    """Callable ``(q, qd, qdd) -> tau_m`` (N m) in float64 from a snapshot of ``model``.

    Takes (n,) or (B, n) arrays. Later changes to the model's weights are not seen.
    """

    def __init__(self, model: LagrangianModel):
        require_network(model, "the numpy torque")
        c = model.config
        self.dof = c.dof
        self.alpha = float(c.alpha)
        self.scaled = model.scaled  # per-joint scale: q' = q * in_scale, tau = tau' * out_scale
        self.in_scale = model.joint_input_scale().numpy()
        self.out_scale = model.torque_output_scale().numpy()
        self.shift = float(c.diagonal_shift)
        self.epsilon = float(c.diagonal_epsilon)
        self.activation = c.activation
        self.mass = _layers(model.mass_net)
        self.gravity = None if model.gravity_net is None else _layers(model.gravity_net)
        self.friction = None if model.friction_net is None else _layers(model.friction_net)
        self.head = (None if model.friction_head is None else
                     {k: v.numpy() for k, v in model.friction_head.virtual_constants().items()})
        self.m = model.n_entries
        n = c.dof
        rows, cols = np.tril_indices(n, -1)
        self._diag_flat = np.arange(n) * (n + 1)  # the model's entry order: diag, then lower
        self._lower_flat = rows * n + cols

    def _act(self, a):
        return activation_and_slope(self.activation, a)

    def _mlp(self, layers, x):
        for wt, b in layers[:-1]:
            x = self._act(x @ wt + b)[0]
        wt, b = layers[-1]
        return x @ wt + b

    def __call__(self, q, qd, qdd) -> np.ndarray:
        # One path for (n,) and (B, n): a single state stays 1-D, so the products below
        # are plain matrix-vector products (the controller's case, where overhead rules).
        q, qd, qdd = (np.asarray(v, dtype=np.float64) for v in (q, qd, qdd))
        if not (q.shape == qd.shape == qdd.shape and q.shape[-1:] == (self.dof,)):
            states(self.dof, "the model", q=q, qd=qd, qdd=qdd)  # raises with the reason
        if self.scaled:
            q, qd, qdd = q * self.in_scale, qd * self.in_scale, qdd * self.in_scale
        n, m = self.dof, self.m
        x, dx, slopes = q, qd, []
        for wt, b in self.mass[:-1]:
            x, s = self._act(x @ wt + b)
            dx = s * (dx @ wt)
            slopes.append(s)
        wt, b = self.mass[-1]
        out, dout = x @ wt + b, dx @ wt
        raw = out[..., :n] + self.shift
        sd = 0.5 * (1.0 + np.tanh(0.5 * raw))
        flat = q.shape[:-1] + (n * n,)
        L, Ld = np.zeros(flat), np.zeros(flat)
        L[..., self._diag_flat] = _softplus(raw) + self.epsilon
        L[..., self._lower_flat] = out[..., n:m]
        Ld[..., self._diag_flat] = sd * dout[..., :n]
        Ld[..., self._lower_flat] = dout[..., n:m]
        L, Ld = L.reshape(q.shape[:-1] + (n, n)), Ld.reshape(q.shape[:-1] + (n, n))
        v = (qd[..., None, :] @ L)[..., 0, :]  # L^T qd
        inertia = (L @ (qdd[..., None, :] @ L)[..., 0, :, None])[..., 0]  # L L^T qdd
        u = (qd[..., None, :] @ Ld)[..., 0, :]  # Ldot^T qd
        h_dot_qd = (Ld @ v[..., None] + L @ u[..., None])[..., 0]
        outer = (qd[..., :, None] * v[..., None, :]).reshape(flat)
        bar = np.concatenate([outer[..., self._diag_flat] * sd, outer[..., self._lower_flat]],
                             axis=-1)
        z = bar @ wt[:, :m].T
        for (wt, _), s in zip(reversed(self.mass[:-1]), reversed(slopes), strict=True):
            z = (z * s) @ wt.T
        g = out[..., m:] if self.gravity is None else self._mlp(self.gravity, q)
        tau = inertia + h_dot_qd - z + g
        if self.friction is not None:
            tau -= self._mlp(self.friction, qd)
        if self.head is not None:
            tau -= friction_head(self.head, qd)
        tau = tau * self.out_scale if self.scaled else tau / self.alpha
        if not math.isfinite(tau.sum()):  # one check of the result covers every input
            states(self.dof, "the model", q=q, qd=qd, qdd=qdd)
            raise DataError("the torque overflowed (inputs far outside the training range)")
        return tau
