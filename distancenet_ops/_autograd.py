"""Autograd for the correlation ops: every backend's op has the signature (input1, input2, kernel_size,
max_displacement, stride1, stride2, padding) and a backward op of its own that returns both input gradients."""

import torch


def register_correlation_autograd(op, backward_op) -> None:
    """Make `op` (a torch.library op or its qualified name) differentiable through `backward_op`, which is
    called as backward_op(grad_output, input1, input2, *params) -> (grad_input1, grad_input2)."""

    def setup_context(ctx, inputs, output):
        input1, input2, *params = inputs
        ctx.save_for_backward(input1, input2)
        ctx.params = params

    def backward(ctx, grad_output):
        input1, input2 = ctx.saved_tensors
        grad1, grad2 = backward_op(grad_output, input1, input2, *ctx.params)
        return (grad1, grad2) + (None,) * len(ctx.params)

    torch.library.register_autograd(op, backward, setup_context=setup_context)
