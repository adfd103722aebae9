"""Post-training int8 quantization of a Lagrangian model and its integer reference torque.

Scheme (what the generated C does, bit for bit):

* weights: symmetric int8 per output channel, ``W ~ s_w[o] * Wq[o, i]``; biases int32 in
  units of ``s_w[o] * s_in``;
* a network's input (q or qd, and the tangent qd) is int16 (``INPUT_LEVELS`` = 32767
  levels: at 127, a joint range of 2 pi would be cut into 0.025 rad steps, which alone
  cost about 1 % of g), so the first layer multiplies int8 weights by int16 codes;
* every other vector between layers (activations, the forward-mode tangents along qd, the
  reverse-pass cotangents) is int8 with one calibrated scale per tensor (max |value| on the
  calibration states / 127). Both derivative passes are linear in their input (qd, and the
  output cotangent qd v^T), so each sample's input is first divided by its own largest
  entry (a float32 max over n or n(n+1)/2 values) and the pass's output multiplied back
  (``QuantNet.row_normalized``): the scales are calibrated on these unit-peak inputs, and a
  slow state keeps the full 127 levels instead of the few that a scale set by the fastest
  calibration state would leave it;
* dot products accumulate in int32; requantization multiplies by a fixed-point multiplier
  (a 31-bit mantissa and a right shift, with rounding), as in TFLite/CMSIS-NN;
* hidden activations and their slopes come from 257-entry int16 tables over the 16-bit
  requantized pre-activation, linearly interpolated in integer arithmetic;
* the network outputs are dequantized to float32, and the Cholesky assembly
  (H qdd + c + g - f, the softplus diagonal, the 1/alpha scaling) runs in float32 with
  penndyn's own exp/log (no libc), so the whole torque needs no floating-point network
  arithmetic.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from penndyn._checks import states
from penndyn.errors import PenndynError
from penndyn.models import activation_and_slope, require_network
from penndyn.quant import _f32math as fm

F = np.float32
TABLE_SIZE = 257
TANH_RANGE = 8.0  # pre-activations beyond +-8 saturate: tanh(8) = 1 - 2e-7


class QuantizationError(PenndynError):
    """A model or calibration set that cannot be quantized."""


def fixed_point(multiplier) -> tuple[np.ndarray, np.ndarray]:
    """Per-entry (mult, shift) with multiplier ~ mult * 2^-shift, mult in [2^30, 2^31)."""
    m = np.atleast_1d(np.asarray(multiplier, dtype=np.float64))
    if np.any(~np.isfinite(m)) or np.any(m <= 0):
        raise QuantizationError("requantization multipliers must be finite and > 0")
    mant, exp = np.frexp(m)
    mult = np.round(mant * 2.0**31).astype(np.int64)
    carry = mult == 2**31
    mult[carry] //= 2
    exp = exp + carry
    shift = 31 - exp.astype(np.int64)
    if np.any(shift < 1):
        raise QuantizationError(f"a requantization multiplier is too large ({m.max():.3g})")
    # Tiny multipliers: drop mantissa bits so that the shift stays <= 62.
    excess = np.maximum(shift - 62, 0)
    mult = mult >> np.minimum(excess, 62)
    shift = shift - excess
    return mult.astype(np.int64), shift.astype(np.int64)


def requantize(x: np.ndarray, mult: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """x * mult / 2^shift, rounded, saturated to int32 (C: ``pd_rq``).

    For shift >= 32 (multipliers under 0.5): the rounded top 32 bits of x * mult (what
    SMMULR computes), then a rounding right shift by ``shift - 32``: two roundings, within
    one step of the exact value. For smaller shifts: one rounding shift of x * mult.
    """
    x = np.asarray(x, np.int64)
    mult = np.broadcast_to(np.asarray(mult, np.int64), np.broadcast_shapes(
        np.shape(x), np.shape(mult)))
    shift = np.broadcast_to(np.asarray(shift, np.int64), mult.shape)
    direct = (x * mult + (np.int64(1) << np.maximum(shift - 1, 0))) >> np.minimum(shift, 62)
    hi = (x * mult + (np.int64(1) << 31)) >> 32
    s = np.maximum(shift - 32, 0)
    two_step = (hi + ((np.int64(1) << np.maximum(s - 1, 0)) * (s > 0))) >> s
    return np.clip(np.where(shift < 32, direct, two_step), -(2**31), 2**31 - 1)


def table_lookup(table: np.ndarray, a16: np.ndarray) -> np.ndarray:
    """Interpolated table value at a 16-bit pre-activation, in 1/256 of a table unit."""
    u = np.asarray(a16, np.int64) + 32768
    i, f = u >> 8, u & 255
    lo = table[i].astype(np.int64)
    return lo * 256 + (table[i + 1].astype(np.int64) - lo) * f


@dataclass(frozen=True)
class HiddenLayer:
    """Requantization and activation of one hidden layer."""

    act_mult: np.ndarray  # (out,) acc -> 16-bit pre-activation
    act_shift: np.ndarray
    act_scale: float  # real value of one pre-activation step
    value_table: np.ndarray  # int16 (257,): activation * 256 / out_scale
    slope_table: np.ndarray  # int16 (257,): activation' * 32767
    out_scale: float  # real value of one int8 step of the activation (next input scale)
    tan_mult: np.ndarray | None = None  # (out,) tangent acc -> next tangent's int8 units
    tan_shift: np.ndarray | None = None
    rev_mult: np.ndarray | None = None  # (out,) cotangent acc * slope -> this layer's u
    rev_shift: np.ndarray | None = None


@dataclass(frozen=True)
class QuantNet:
    """An int8 MLP. ``tangent``: it also has the forward-mode and reverse passes."""

    activation: str
    weights: list[np.ndarray]  # int8 (out, in)
    biases: list[np.ndarray]  # int32 (out,)
    input_scale: float  # real value of one int16 step of the network input
    hidden: list[HiddenLayer]
    out_dequant: np.ndarray  # float32 (out,): s_w * s_in of the last layer
    tangent_input_scale: float | None = None
    tangent_dequant: np.ndarray | None = None  # float32 (out,)
    reverse_rows: int = 0  # outputs that get a cotangent (the L entries)
    reverse_quant: np.ndarray | None = None  # float32 (rows,): s_w / s_u of the last layer
    reverse_dequant: float | None = None  # real value of one step of the input gradient
    #: float32 (in,): the input normalization, x * input_gain + input_offset before the
    #: int8 input (tangents: dx * input_gain; the input gradient is multiplied by the gain)
    input_gain: np.ndarray | None = None
    input_offset: np.ndarray | None = None
    #: the tangent input and the output cotangent are divided by their row's peak |value|
    #: before int8 and the pass's result multiplied by it (see the module's docstring)
    row_normalized: bool = False
    #: levels of the int16 input codes (``INPUT_LEVELS`` for new quantizations)
    input_levels: float = 127.0

    @property
    def widths(self) -> list[int]:
        return [self.weights[0].shape[1], *(w.shape[0] for w in self.weights)]


@dataclass(frozen=True)
class QuantizedModel:
    """An int8 Lagrangian model: the networks plus the float32 assembly constants."""

    dof: int
    kind: str
    alpha: float
    diagonal_shift: float
    diagonal_epsilon: float
    mass: QuantNet
    gravity: QuantNet | None
    friction: QuantNet | None
    calibration_samples: int = 0
    #: Per-joint scaling (None: the scalar alpha): q' = q * joint_input_scale (float32)
    #: before the networks, tau = tau' * torque_output_scale (float32) after them.
    joint_input_scale: np.ndarray | None = None
    torque_output_scale: np.ndarray | None = None
    #: The structured friction head's constants (float32, on virtual speeds; see
    #: ``FrictionHead.virtual_constants``), computed in float32 beside the int8 nets.
    friction_head: dict[str, np.ndarray] | None = None

    @property
    def n_entries(self) -> int:
        return self.dof * (self.dof + 1) // 2


# -- calibration ----------------------------------------------------------------------------
def _scale(values: np.ndarray, steps: float = 127.0) -> float:
    peak = float(np.max(np.abs(values))) if values.size else 0.0
    return max(peak, 1e-12) / steps


def _layers(net) -> list[tuple[np.ndarray, np.ndarray]]:
    return [(layer.weight.detach().double().numpy(), layer.bias.detach().double().numpy())
            for layer in net.layers]


def _normalization(net) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The network's input normalization (gain, offset) in float32, or (None, None).

    It stays a float32 step before the int8 input (not folded into the first layer): one
    int8 scale for an input whose joints span very different ranges (q' = q / k) would
    leave the small ones a few levels."""
    if not net.normalized:
        return None, None
    return (net.input_gain.detach().double().numpy().astype(F),
            net.input_offset.detach().double().numpy().astype(F))


def _tables(activation: str, act_scale: float, out_scale: float) -> tuple[np.ndarray, ...]:
    x = act_scale * (np.arange(TABLE_SIZE) * 256.0 - 32768.0)
    z, s = activation_and_slope(activation, x)
    value = np.clip(np.round(z / out_scale * 256.0), -32767, 32767).astype(np.int16)
    slope = np.clip(np.round(s * 32767.0), 0, 32767).astype(np.int16)
    return value, slope


def _quantize_net(net, activation: str, x: np.ndarray, dx: np.ndarray | None = None,
                  out_bar=None, reverse_rows: int = 0) -> QuantNet:
    """Quantize one MLP from float64 calibration passes on inputs ``x`` (and tangents
    ``dx``; ``out_bar(out, dout)`` gives the output cotangents for the reverse pass)."""
    layers = _layers(net)
    gain, offset = _normalization(net)
    if gain is not None:  # calibrate on what the int8 input will hold
        x = (x.astype(F) * gain + offset).astype(np.float64)
        if dx is not None:
            dx = (dx.astype(F) * gain).astype(np.float64)
    for w, b in layers:
        if not (np.all(np.isfinite(w)) and np.all(np.isfinite(b))):
            raise QuantizationError("the model has non-finite weights; it cannot be exported")
    qw, sw, qb = [], [], []
    in_scale = _scale(x, INPUT_LEVELS)
    tangent = dx is not None
    if tangent and ROW_NORMALIZED:
        dx = dx / _row_peak(dx)[:, None]
    scales_in, tan_scales, slopes, pre = [in_scale], [], [], []
    if tangent:
        tan_scales.append(_scale(dx, INPUT_LEVELS))
    h, dh = x, dx
    # forward (and tangent) calibration
    for li, (w, b) in enumerate(layers):
        s_w = np.max(np.abs(w), axis=1) / 127.0
        s_w[s_w == 0] = 1.0
        sw.append(s_w)
        qw.append(np.clip(np.round(w / s_w[:, None]), -127, 127).astype(np.int8))
        qb.append(np.clip(np.round(b / (s_w * scales_in[li])), -(2**31), 2**31 - 1)
                  .astype(np.int32))
        a = h @ w.T + b
        if li == len(layers) - 1:
            out = a
            dout = dh @ w.T if tangent else None
            break
        z, s = activation_and_slope(activation, a)
        pre.append(a)
        slopes.append(s)
        if tangent:
            dh = s * (dh @ w.T)
            tan_scales.append(_scale(dh))
        h = z
        if activation == "tanh":
            scales_in.append(1.0 / 127.0)
        else:
            scales_in.append(float(np.logaddexp(0.0, _act_range(activation, a))) / 127.0)
    # reverse calibration: u_l = s_w,l * (cotangent on layer l's outputs)
    u_scales = [0.0] * len(layers)
    if out_bar is not None:
        bar = out_bar(out, dout)  # (B, reverse_rows)
        if ROW_NORMALIZED:
            bar = bar / _row_peak(bar)[:, None]
        w_last = layers[-1][0][:reverse_rows]
        u_scales[-1] = _scale(bar * sw[-1][:reverse_rows])
        zbar = bar @ w_last
        for li in range(len(layers) - 2, -1, -1):
            cb = zbar * slopes[li]
            u_scales[li] = _scale(cb * sw[li])
            zbar = cb @ layers[li][0]
    hidden = []
    for li in range(len(layers) - 1):
        act_range = _act_range(activation, pre[li])
        act_scale = act_range / 32767.0
        value, slope = _tables(activation, act_scale, scales_in[li + 1])
        mult, shift = fixed_point(sw[li] * scales_in[li] / act_scale)
        extra = {}
        if tangent:
            extra["tan_mult"], extra["tan_shift"] = fixed_point(
                sw[li] * tan_scales[li] / tan_scales[li + 1])
        if out_bar is not None:
            extra["rev_mult"], extra["rev_shift"] = fixed_point(
                u_scales[li + 1] * sw[li] / u_scales[li])
        hidden.append(HiddenLayer(mult, shift, act_scale, value, slope, scales_in[li + 1],
                                  **extra))
    return QuantNet(
        activation=activation, weights=qw, biases=qb,
        input_scale=in_scale, hidden=hidden,
        out_dequant=(sw[-1] * scales_in[-1]).astype(F),
        tangent_input_scale=tan_scales[0] if tangent else None,
        tangent_dequant=(sw[-1] * tan_scales[-1]).astype(F) if tangent else None,
        reverse_rows=reverse_rows if out_bar is not None else 0,
        reverse_quant=(sw[-1][:reverse_rows] / u_scales[-1]).astype(F)
        if out_bar is not None else None,
        reverse_dequant=u_scales[0] if out_bar is not None else None,
        input_gain=gain, input_offset=offset,
        row_normalized=ROW_NORMALIZED and (tangent or out_bar is not None),
        input_levels=INPUT_LEVELS,
    )


#: New quantizations normalize the derivative passes' inputs per sample (``QuantNet``).
ROW_NORMALIZED = True
#: Levels of a network's int16 input (q, qd and the tangent qd; see the module's docstring).
INPUT_LEVELS = 32767.0


def _row_peak(x: np.ndarray) -> np.ndarray:
    """max |x| of each row (1 where a row is all zeros), in x's dtype: the C's loop."""
    peak = np.max(np.abs(x), axis=1).astype(x.dtype)
    return np.where(peak > 0, peak, x.dtype.type(1))


def _act_range(activation: str, a: np.ndarray) -> float:
    if activation == "tanh":
        return TANH_RANGE
    return max(float(np.max(np.abs(a))), 1e-3)


def quantize(model, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray | None = None,
             samples: int = 4096, seed: int = 0) -> QuantizedModel:
    """Post-training int8 quantization of ``model`` calibrated on states (q, qd) (rad,
    rad/s), e.g. a training set's; ``samples`` of them are drawn at random."""
    require_network(model, "int8 quantization")
    c = model.config
    q, qd = np.asarray(q, np.float64), np.asarray(qd, np.float64)
    if q.ndim != 2 or q.shape != qd.shape or q.shape[1] != c.dof:
        raise QuantizationError(f"calibration states must be (samples, {c.dof}); got "
                                f"{q.shape} and {qd.shape}")
    if len(q) == 0 or not (np.all(np.isfinite(q)) and np.all(np.isfinite(qd))):
        raise QuantizationError("calibration states must be non-empty and finite")
    if len(q) > samples:
        pick = np.random.default_rng(seed).choice(len(q), samples, replace=False)
        q, qd = q[pick], qd[pick]
    n, m = c.dof, model.n_entries
    input_scale = output_scale = None
    if model.scaled:  # calibrate in the virtual coordinates the networks see
        input_scale = model.joint_input_scale().numpy().astype(F)
        output_scale = model.torque_output_scale().numpy().astype(F)
        q = (q.astype(F) * input_scale).astype(np.float64)
        qd = (qd.astype(F) * input_scale).astype(np.float64)

    def mass_bar(out, dout):
        raw = out[:, :n] + c.diagonal_shift
        L = np.zeros((len(out), n, n))
        rows, cols = np.tril_indices(n, -1)
        L[:, np.arange(n), np.arange(n)] = np.logaddexp(0.0, raw) + c.diagonal_epsilon
        L[:, rows, cols] = out[:, n:m]
        v = np.einsum("bij,bi->bj", L, qd)
        sd = 0.5 * (1.0 + np.tanh(0.5 * raw))
        diag = qd * v * sd
        lower = qd[:, rows] * v[:, cols]
        return np.concatenate([diag, lower], axis=1)

    mass = _quantize_net(model.mass_net, c.activation, q, qd, mass_bar, m)
    gravity = (None if model.gravity_net is None
               else _quantize_net(model.gravity_net, c.activation, q))
    friction = (None if model.friction_net is None
                else _quantize_net(model.friction_net, c.activation, qd))
    head = (None if model.friction_head is None else
            {k: v.numpy().astype(F) for k, v in model.friction_head.virtual_constants().items()})
    return QuantizedModel(n, c.kind, float(c.alpha), float(c.diagonal_shift),
                          float(c.diagonal_epsilon), mass, gravity, friction, len(q),
                          input_scale, output_scale, head)


# -- the integer reference ------------------------------------------------------------------
def _hidden_forward(layer: HiddenLayer, acc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a16 = np.clip(requantize(acc, layer.act_mult, layer.act_shift), -32768, 32767)
    z = np.clip((table_lookup(layer.value_table, a16) + 32768) >> 16, -127, 127)
    slope = (table_lookup(layer.slope_table, a16) + 128) >> 8
    return z, slope


def _net_forward(net: QuantNet, x: np.ndarray, dx: np.ndarray | None = None):
    """Float32 outputs (and tangents) of an int8 network, plus the slopes."""
    if net.input_gain is not None:
        x = x * net.input_gain + net.input_offset
        dx = None if dx is None else dx * net.input_gain
    h = fm.quantize(x, F(1.0 / net.input_scale), net.input_levels)
    peak = None
    if dx is not None and net.row_normalized:
        peak = _row_peak(dx)
        dx = dx * (F(1) / peak)[:, None]
    dh = None if dx is None else fm.quantize(dx, F(1.0 / net.tangent_input_scale),
                                             net.input_levels)
    slopes = []
    for li, layer in enumerate(net.hidden):
        w = net.weights[li].astype(np.int64)
        acc = h @ w.T + net.biases[li]
        if dh is not None:
            t = requantize(dh @ w.T, layer.tan_mult, layer.tan_shift)
        h, s = _hidden_forward(layer, acc)
        slopes.append(s)
        if dh is not None:
            dh = np.clip((t * s + 16384) >> 15, -127, 127)
    w = net.weights[-1].astype(np.int64)
    out = (h @ w.T + net.biases[-1]).astype(F) * net.out_dequant
    dout = None if dh is None else (dh @ w.T).astype(F) * net.tangent_dequant
    if peak is not None:
        dout = dout * peak[:, None]
    return out, dout, slopes


def _net_input_gradient(net: QuantNet, slopes, out_bar: np.ndarray) -> np.ndarray:
    rows = net.reverse_rows
    peak = None
    if net.row_normalized:
        peak = _row_peak(out_bar)
        out_bar = out_bar * (F(1) / peak)[:, None]
    u = fm.quantize(out_bar * net.reverse_quant, F(1))
    acc = u @ net.weights[-1][:rows].astype(np.int64)
    for li in range(len(net.hidden) - 1, -1, -1):
        layer = net.hidden[li]
        t = (acc * slopes[li] + 16384) >> 15
        u = np.clip(requantize(t, layer.rev_mult, layer.rev_shift), -127, 127)
        acc = u @ net.weights[li].astype(np.int64)
    grad = acc.astype(F) * F(net.reverse_dequant)
    if peak is not None:
        grad = grad * peak[:, None]
    return grad if net.input_gain is None else grad * net.input_gain


def _sum_products(pairs) -> np.ndarray:
    """0 + a0 b0 + a1 b1 + ... in float32, left to right (the C's loop order)."""
    total = None
    for a, b in pairs:
        term = a * b
        total = term if total is None else total + term
    return total


def friction_head_f32(c: dict[str, np.ndarray], qd: np.ndarray) -> np.ndarray:
    """The structured friction head in float32, operation for operation as the C's
    ``pd_friction_head``."""
    s = fm.tanh(qd * c["ivc"])
    x = qd * c["ivs"]
    dry = (c["fc"] + c["fa"] * s) + c["fs"] * fm.exp(-(x * x))
    return -((c["fv"] * qd) + dry * s)


def int8_torque(qm: QuantizedModel, q, qd, qdd) -> np.ndarray:
    """tau_m (N m), float32 (B, n), exactly as the generated int8 C computes it."""
    checked = states(qm.dof, "the quantized model", q=q, qd=qd, qdd=qdd)
    q, qd, qdd = (v.astype(F) for v in checked)
    if qm.joint_input_scale is not None:  # the C: q'[i] = q[i] * PD_JSCALE[i]
        q, qd, qdd = (x * qm.joint_input_scale for x in (q, qd, qdd))
    n, m = qm.dof, qm.n_entries
    out, dout, slopes = _net_forward(qm.mass, q, qd)
    rows, cols = np.tril_indices(n, -1)
    L = [[None] * n for _ in range(n)]
    Ld = [[None] * n for _ in range(n)]
    sd = []
    for i in range(n):
        raw = out[:, i] + F(qm.diagonal_shift)
        L[i][i] = fm.softplus(raw) + F(qm.diagonal_epsilon)
        s = fm.sigmoid(raw)
        sd.append(s)
        Ld[i][i] = s * dout[:, i]
    for k, (r, cc) in enumerate(zip(rows, cols, strict=True)):
        L[r][cc] = out[:, n + k]
        Ld[r][cc] = dout[:, n + k]
    # v = L^T qd, w = L^T qdd, u = Ld^T qd (sums over rows i >= j)
    v = [_sum_products((L[i][j], qd[:, i]) for i in range(j, n)) for j in range(n)]
    w = [_sum_products((L[i][j], qdd[:, i]) for i in range(j, n)) for j in range(n)]
    u = [_sum_products((Ld[i][j], qd[:, i]) for i in range(j, n)) for j in range(n)]
    inertia = [_sum_products((L[i][j], w[j]) for j in range(i + 1)) for i in range(n)]
    h_dot_qd = [_sum_products((Ld[i][j], v[j]) for j in range(i + 1))
                + _sum_products((L[i][j], u[j]) for j in range(i + 1)) for i in range(n)]
    bar = [qd[:, i] * v[i] * sd[i] for i in range(n)]
    bar += [qd[:, r] * v[cc] for r, cc in zip(rows, cols, strict=True)]
    grad = _net_input_gradient(qm.mass, slopes, np.stack(bar, axis=1))
    if qm.gravity is None:
        g = out[:, m:m + n]
    else:
        g = _net_forward(qm.gravity, q)[0]
    f = _net_forward(qm.friction, qd)[0] if qm.friction is not None else None
    if qm.friction_head is not None:
        h = friction_head_f32(qm.friction_head, qd)
        f = h if f is None else f + h
    inv_alpha = F(1.0 / qm.alpha)
    tau = []
    for i in range(n):
        t = ((inertia[i] + h_dot_qd[i]) - grad[:, i]) + g[:, i]
        if f is not None:
            t = t - f[:, i]
        tau.append(t * (inv_alpha if qm.torque_output_scale is None
                         else qm.torque_output_scale[i]))
    return np.stack(tau, axis=1)


def _output_scale(qm: QuantizedModel) -> np.ndarray:
    return (F(1.0 / qm.alpha) if qm.torque_output_scale is None else qm.torque_output_scale)


def int8_gravity(qm: QuantizedModel, q) -> np.ndarray:
    """g(q) (N m), float32 (B, n), exactly as the generated int8 ``penndyn_gravity``."""
    (q,) = (v.astype(F) for v in states(qm.dof, "the quantized model", q=q))
    if qm.joint_input_scale is not None:
        q = q * qm.joint_input_scale
    if qm.gravity is None:
        g = _net_forward(qm.mass, q)[0][:, qm.n_entries:qm.n_entries + qm.dof]
    else:
        g = _net_forward(qm.gravity, q)[0]
    return g * _output_scale(qm)


def int8_friction(qm: QuantizedModel, qd) -> np.ndarray:
    """The friction estimate f(qd) (N m), float32 (B, n), exactly as the generated int8
    ``penndyn_friction``; zeros for a model without friction."""
    (qd,) = (v.astype(F) for v in states(qm.dof, "the quantized model", qd=qd))
    if qm.joint_input_scale is not None:
        qd = qd * qm.joint_input_scale
    f = _net_forward(qm.friction, qd)[0] if qm.friction is not None else None
    if qm.friction_head is not None:
        h = friction_head_f32(qm.friction_head, qd)
        f = h if f is None else f + h
    if f is None:
        return np.zeros_like(qd)
    return f * _output_scale(qm)
