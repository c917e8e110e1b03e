"""One GGNN layer's recurrence over a whole sequence, with a hand-written backward (BPTT).

Training backpropagates through 250 small steps; with autograd every step records ~15 nodes and
its own weight-gradient products, and the backward pass is launch-bound on a CPU. Here the
forward runs without recording, keeps what the backward needs in preallocated tensors, and the
backward walks the steps once with a handful of operations per step; the weight gradient is
one product over all steps. Same mathematics as ``GGNNPolicy.step`` (tested against it, and
with ``torch.autograd.gradcheck``).

Per step t, with taps Z_t = [z_0, …, z_K] concatenated along features (instantaneous:
z_0 = x_{t−1}, z_k = S_t z_{k−1}; unit-delayed: z_0 = x_{t−1}, z_k = S_t ζ_{k−1}(t−1), ζ the
previous step's taps) and the input's precomputed contribution I_t = [B_S(u), B̂_S(u), B̃_S(u)]:

    P = Z_t W,  [q̂, q̃] = σ(P[F:] + I_t[F:] + [b̂, b̃]),  x_t = tanh(q̂ ∘ P[:F] + q̃ ∘ I_t[:F] + b)
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor


class GatedRecurrence(torch.autograd.Function):
    """x_1..x_T of one layer from x_0 = 0: inputs (B, T, N, 3F), supports (B, T, N, N) → (B, T, N, F)."""

    @staticmethod
    def forward(
        ctx: Any,
        inputs: Tensor,
        supports: Tensor,
        weight: Tensor,
        gate_bias: Tensor,
        bias: Tensor,
        taps: int,
        delayed: bool,
    ) -> Tensor:
        batch, steps, agents, three_f = inputs.shape
        f = three_f // 3
        k = taps
        dtype = inputs.dtype
        inputs_t = inputs.transpose(0, 1)  # (T, B, N, 3F) views, one per step
        gate_inputs = inputs_t[..., f:] + gate_bias  # everything of the gates that is known up front
        z_all = torch.empty(steps, batch, agents, (k + 1) * f, dtype=dtype)
        p_all = torch.empty(steps, batch, agents, three_f, dtype=dtype)
        gates_all = torch.empty(steps, batch, agents, 2 * f, dtype=dtype)
        x_all = torch.empty(steps, batch, agents, f, dtype=dtype)
        x = torch.zeros(batch, agents, f, dtype=dtype)
        previous = [torch.zeros(batch, agents, f, dtype=dtype) for _ in range(k)]
        for t in range(steps):
            support = supports[:, t]
            tap_list = [x]
            for hop in range(k):
                tap_list.append(support @ (tap_list[-1] if not delayed else previous[hop]))
            if delayed:
                previous = tap_list[:k]
            torch.cat(tap_list, dim=-1, out=z_all[t])
            p = p_all[t]
            torch.mm(z_all[t].view(-1, z_all.shape[-1]), weight, out=p.view(-1, three_f))
            gates = torch.sigmoid(p[..., f:] + gate_inputs[t], out=gates_all[t])
            x = torch.tanh(
                torch.addcmul(gates[..., :f] * p[..., :f], gates[..., f:], inputs_t[t, ..., :f]) + bias,
                out=x_all[t],
            )
        # Everything the backward multiplies by, for all steps at once:
        # dP = dh ∘ [q̂, q̂(1−q̂)∘a, q̃(1−q̃)∘c], dI = [dh ∘ q̃, dP[F:]], dh = dx ∘ (1 − x²).
        q_hat, q_tilde = gates_all[..., :f], gates_all[..., f:]
        factors = torch.stack(
            [q_hat, q_hat * (1 - q_hat) * p_all[..., :f], q_tilde * (1 - q_tilde) * inputs_t[..., :f]], dim=-2
        )
        ctx.save_for_backward(supports, weight, z_all, factors, 1 - x_all * x_all, q_tilde)
        ctx.taps, ctx.delayed = k, delayed
        return x_all.permute(1, 0, 2, 3)

    @staticmethod
    def backward(ctx: Any, grad_states: Tensor) -> tuple[Tensor | None, ...]:
        supports, weight, z_all, factors, tanh_slope, q_tilde = ctx.saved_tensors
        k, delayed = ctx.taps, ctx.delayed
        steps, batch, agents, _, f = factors.shape
        dtype = factors.dtype
        grad_t = grad_states.transpose(0, 1)
        dh_all = torch.empty(steps, batch, agents, f, dtype=dtype)
        d_p_all = torch.empty(steps, batch, agents, 3, f, dtype=dtype)
        weight_t = weight.t()
        carry = torch.zeros(batch, agents, f, dtype=dtype)
        from_next = [torch.zeros(batch, agents, f, dtype=dtype) for _ in range(k)]
        for t in range(steps - 1, -1, -1):
            dh = torch.mul(grad_t[t] + carry, tanh_slope[t], out=dh_all[t])
            d_p = torch.mul(dh.unsqueeze(-2), factors[t], out=d_p_all[t]).view(batch, agents, 3 * f)
            d_z = torch.mm(d_p.reshape(-1, 3 * f), weight_t).view(batch, agents, -1)
            if k == 0:
                carry = d_z
                continue
            d_taps = list(d_z.split(f, dim=-1))
            support_t = supports[:, t].transpose(-1, -2)
            if delayed:
                for hop in range(k):
                    d_taps[hop] = d_taps[hop] + from_next[hop]
                from_next = [support_t @ d_taps[hop + 1] for hop in range(k)]
            else:
                for hop in range(k, 0, -1):
                    d_taps[hop - 1] = d_taps[hop - 1] + support_t @ d_taps[hop]
            carry = d_taps[0]
        flat_p = d_p_all.reshape(-1, 3 * f)
        d_weight = z_all.reshape(-1, z_all.shape[-1]).t() @ flat_p
        d_gates = d_p_all[..., 1:, :]
        d_inputs = torch.cat([(dh_all * q_tilde).unsqueeze(-2), d_gates], dim=-2).reshape(
            steps, batch, agents, 3 * f
        )
        d_gate_bias = d_gates.sum(dim=(0, 1, 2)).reshape(-1)
        return d_inputs.transpose(0, 1), None, d_weight, d_gate_bias, dh_all.sum(dim=(0, 1, 2)), None, None


def gated_recurrence(
    inputs: Tensor,
    supports: Tensor,
    weight: Tensor,
    gate_bias: Tensor,
    bias: Tensor,
    taps: int,
    delayed: bool,
) -> Tensor:
    """:class:`GatedRecurrence` as a function (see the module docstring for the arguments)."""
    out: Tensor = GatedRecurrence.apply(inputs, supports, weight, gate_bias, bias, taps, delayed)
    return out
