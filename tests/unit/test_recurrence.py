"""The hand-written BPTT of one GGNN layer: gradients against autograd's, both filter forms."""

from __future__ import annotations

import pytest
import torch

from swarm_runtime.model.recurrence import GatedRecurrence, gated_recurrence


def reference(inputs, supports, weight, gate_bias, bias, k: int, delayed: bool):  # type: ignore[no-untyped-def]
    """The same recurrence written with autograd operations."""
    batch, steps, agents, three_f = inputs.shape
    f = three_f // 3
    x = torch.zeros(batch, agents, f, dtype=inputs.dtype)
    previous = [torch.zeros_like(x) for _ in range(k)]
    out = []
    for t in range(steps):
        taps = [x]
        for hop in range(k):
            taps.append(supports[:, t] @ (previous[hop] if delayed else taps[-1]))
        previous = taps[:k]
        p = torch.cat(taps, dim=-1) @ weight
        gates = torch.sigmoid(p[..., f:] + inputs[:, t, :, f:] + gate_bias)
        x = torch.tanh(gates[..., :f] * p[..., :f] + gates[..., f:] * inputs[:, t, :, :f] + bias)
        out.append(x)
    return torch.stack(out, dim=1)


@pytest.mark.parametrize("delayed", [False, True])
@pytest.mark.parametrize("k", [0, 1, 2])
def test_backward_matches_autograd(delayed: bool, k: int) -> None:
    g = torch.Generator().manual_seed(k + 10 * delayed)
    b, t, n, f = 2, 5, 3, 4
    inputs = torch.randn(b, t, n, 3 * f, generator=g, dtype=torch.float64, requires_grad=True)
    supports = torch.randn(b, t, n, n, generator=g, dtype=torch.float64) * 0.5
    weight = torch.randn((k + 1) * f, 3 * f, generator=g, dtype=torch.float64, requires_grad=True)
    gate_bias = torch.randn(2 * f, generator=g, dtype=torch.float64, requires_grad=True)
    bias = torch.randn(f, generator=g, dtype=torch.float64, requires_grad=True)
    args = (inputs, supports, weight, gate_bias, bias)
    got = GatedRecurrence.apply(*args, k, delayed)
    want = reference(*args, k, delayed)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-12)
    upstream = torch.randn_like(want)
    grads_got = torch.autograd.grad(got, [inputs, weight, gate_bias, bias], upstream)
    grads_want = torch.autograd.grad(want, [inputs, weight, gate_bias, bias], upstream)
    for name, a, w in zip(["inputs", "weight", "gate_bias", "bias"], grads_got, grads_want, strict=True):
        torch.testing.assert_close(a, w, rtol=1e-10, atol=1e-12, msg=name)
    assert torch.autograd.gradcheck(
        lambda i, w, gb, bb: GatedRecurrence.apply(i, supports, w, gb, bb, k, delayed),
        (inputs, weight, gate_bias, bias),
    )


@pytest.mark.parametrize("delayed", [False, True])
def test_the_no_gradient_path_gives_the_same_states_and_keeps_no_graph(delayed: bool) -> None:
    """Validation runs the loop alone; it must give the training forward's states bit for bit."""
    g = torch.Generator().manual_seed(3)
    b, t, n, f, k = 2, 6, 4, 3, 2
    inputs = torch.randn(b, t, n, 3 * f, generator=g, requires_grad=True)
    supports = torch.randn(b, t, n, n, generator=g) * 0.5
    weight = torch.randn((k + 1) * f, 3 * f, generator=g, requires_grad=True)
    gate_bias = torch.randn(2 * f, generator=g, requires_grad=True)
    bias = torch.randn(f, generator=g, requires_grad=True)
    args = (inputs, supports, weight, gate_bias, bias, k, delayed)
    trained = gated_recurrence(*args)
    assert trained.grad_fn is not None  # the branch that records the hand-written backward
    with torch.no_grad():
        validated = gated_recurrence(*args)
    assert validated.grad_fn is None and validated.is_contiguous()
    detached = gated_recurrence(*(a.detach() if isinstance(a, torch.Tensor) else a for a in args))
    assert detached.grad_fn is None
    torch.testing.assert_close(validated, trained.detach(), rtol=0, atol=0)
    torch.testing.assert_close(detached, trained.detach(), rtol=0, atol=0)
