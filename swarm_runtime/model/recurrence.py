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


def _run_steps(
    inputs: Tensor, supports: Tensor, weight: Tensor, gate_bias: Tensor, bias: Tensor, k: int, delayed: bool
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The forward loop: taps Z, products P, gates [q̂, q̃] and states x, all (T, B, N, …)."""
    batch, steps, agents, three_f = inputs.shape
    f = three_f // 3
    dtype = inputs.dtype
    inputs_t = inputs.transpose(0, 1)  # (T, B, N, 3F) views, one per step
    gate_inputs = inputs_t[..., f:] + gate_bias  # everything of the gates that is known up front
    z_all = torch.empty(steps, batch, agents, (k + 1) * f, dtype=dtype)
    p_all = torch.empty(steps, batch, agents, three_f, dtype=dtype)
    gates_all = torch.empty(steps, batch, agents, 2 * f, dtype=dtype)
    x_all = torch.empty(steps, batch, agents, f, dtype=dtype)
    x = torch.zeros(batch, agents, f, dtype=dtype)
    previous = [torch.zeros(batch, agents, f, dtype=dtype) for _ in range(k)]
    # Every per-step view is cut once here and every step writes in place: the loop is
    # launch-bound, so each indexing or allocation it avoids is saved at every step.
    step_supports = supports.unbind(1)
    step_z, step_x = z_all.unbind(0), x_all.unbind(0)
    step_rows = p_all.view(steps, -1, three_f).unbind(0)
    step_p_state, step_p_gates = p_all[..., :f].unbind(0), p_all[..., f:].unbind(0)
    step_gates, step_q_hat, step_q_tilde = (
        gates_all.unbind(0),
        gates_all[..., :f].unbind(0),
        gates_all[..., f:].unbind(0),
    )
    step_gate_inputs, step_input = gate_inputs.unbind(0), inputs_t[..., :f].unbind(0)
    for t in range(steps):
        support = step_supports[t]
        tap_list = [x]
        for hop in range(k):
            tap_list.append(torch.bmm(support, tap_list[-1] if not delayed else previous[hop]))
        if delayed:
            previous = tap_list[:k]
        torch.cat(tap_list, dim=-1, out=step_z[t])
        torch.mm(step_z[t].view(-1, z_all.shape[-1]), weight, out=step_rows[t])
        torch.add(step_p_gates[t], step_gate_inputs[t], out=step_gates[t]).sigmoid_()
        x = torch.mul(step_q_hat[t], step_p_state[t], out=step_x[t])
        x.addcmul_(step_q_tilde[t], step_input[t]).add_(bias).tanh_()
    return z_all, p_all, gates_all, x_all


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
        k = taps
        f = inputs.shape[-1] // 3
        z_all, p_all, gates_all, x_all = _run_steps(inputs, supports, weight, gate_bias, bias, k, delayed)
        inputs_t = inputs.transpose(0, 1)
        # Everything the backward multiplies by, for all steps at once:
        # dP = dh ∘ [q̂, q̂(1−q̂)∘a, q̃(1−q̃)∘c], dI = [dh ∘ q̃, dP[F:]], dh = dx ∘ (1 − x²).
        q_hat, q_tilde = gates_all[..., :f], gates_all[..., f:]
        factors = torch.stack(
            [q_hat, q_hat * (1 - q_hat) * p_all[..., :f], q_tilde * (1 - q_tilde) * inputs_t[..., :f]], dim=-2
        )
        ctx.save_for_backward(supports, weight, z_all, factors, 1 - x_all * x_all, q_tilde)
        ctx.taps, ctx.delayed = k, delayed
        # Contiguous in (B, T, …): every consumer flattens it to rows, and would copy a view each time.
        return x_all.transpose(0, 1).contiguous()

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
        step_grad, step_slope, step_factors = grad_t.unbind(0), tanh_slope.unbind(0), factors.unbind(0)
        step_dh, step_d_p = dh_all.unbind(0), d_p_all.unbind(0)
        step_supports_t = supports.transpose(-1, -2).unbind(1)
        for t in range(steps - 1, -1, -1):
            dh = torch.add(step_grad[t], carry, out=step_dh[t]).mul_(step_slope[t])
            d_p = torch.mul(dh.unsqueeze(-2), step_factors[t], out=step_d_p[t]).view(batch, agents, 3 * f)
            d_z = torch.mm(d_p.view(-1, 3 * f), weight_t).view(batch, agents, -1)
            if k == 0:
                carry = d_z
                continue
            d_taps = list(d_z.split(f, dim=-1))
            support_t = step_supports_t[t]
            if delayed:
                for hop in range(k):
                    d_taps[hop] = d_taps[hop] + from_next[hop]
                from_next = [torch.bmm(support_t, d_taps[hop + 1]) for hop in range(k)]
            else:
                for hop in range(k, 0, -1):
                    d_taps[hop - 1] = d_taps[hop - 1] + torch.bmm(support_t, d_taps[hop])
            carry = d_taps[0]
        flat_p = d_p_all.view(-1, 3 * f)
        d_weight = z_all.view(-1, z_all.shape[-1]).t() @ flat_p
        d_gates = d_p_all[..., 1:, :]
        # Written straight into the inputs' (B, T, …) layout: one pass, no transposing copy after.
        d_inputs = torch.empty(batch, steps, agents, 3, f, dtype=dtype)
        d_inputs_t = d_inputs.transpose(0, 1)
        torch.mul(dh_all, q_tilde, out=d_inputs_t[..., 0, :])
        d_inputs_t[..., 1:, :].copy_(d_gates)
        d_gate_bias = d_gates.sum(dim=(0, 1, 2)).reshape(-1)
        d_inputs = d_inputs.view(batch, steps, agents, 3 * f)
        return d_inputs, None, d_weight, d_gate_bias, dh_all.sum(dim=(0, 1, 2)), None, None


def gated_recurrence(
    inputs: Tensor,
    supports: Tensor,
    weight: Tensor,
    gate_bias: Tensor,
    bias: Tensor,
    taps: int,
    delayed: bool,
) -> Tensor:
    """:class:`GatedRecurrence` as a function (see the module docstring for the arguments).

    Without gradients (validation, evaluation) only the loop runs: nothing is kept for a backward.
    """
    if not torch.is_grad_enabled() or not any(t.requires_grad for t in (inputs, weight, gate_bias, bias)):
        states = _run_steps(inputs, supports, weight, gate_bias, bias, taps, delayed)[3]
        return states.transpose(0, 1).contiguous()
    # torch.autograd.Function.apply is untyped; its result is our forward's tensor
    out: Tensor = GatedRecurrence.apply(inputs, supports, weight, gate_bias, bias, taps, delayed)  # type: ignore[no-untyped-call]
    return out
