"""The learned gate network: causal in time, over per-frame expert outputs.

Input per frame: E expert feature triples plus the motion phase and the skill; output:
mixture logits over the E experts. Causality comes from left-padded temporal
convolutions: the output at frame t sees frames ``t - receptive_field + 1 .. t`` only,
so the same network runs online on a robot.
"""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

__all__ = ["CausalGateNet"]


class _CausalConv(nn.Module):
    """Left-padded dilated temporal convolution as a sum of shifted matrix products.

    ``y[t] = b + sum_j x[t - (k - 1 - j) d] @ W[j]`` with zeros before the first frame:
    what ``nn.Conv(features, (k,), kernel_dilation=(d,), padding=(((k - 1) d, 0),))``
    computes, with the same parameters (``kernel [k, F, H]``, ``bias [H]``) and
    initialisation. Written as k matrix products so that a ``vmap`` over parameters
    (a sweep of gates) stays a batched matrix product instead of a grouped
    convolution, which XLA runs slowly on a CPU.
    """

    features: int
    kernel: int
    dilation: int

    @nn.compact
    def __call__(self, x):  # x [..., T, F] -> [..., T, H]
        w = self.param("kernel", nn.initializers.lecun_normal(),
                       (self.kernel, x.shape[-1], self.features))
        b = self.param("bias", nn.initializers.zeros, (self.features,))
        t = x.shape[-2]
        pad = (self.kernel - 1) * self.dilation
        xp = jnp.pad(x, [(0, 0)] * (x.ndim - 2) + [(pad, 0), (0, 0)])
        y = b
        for j in range(self.kernel):
            y = y + xp[..., j * self.dilation: j * self.dilation + t, :] @ w[j]
        return y


class CausalGateNet(nn.Module):
    """Temporal convolution gate.

    Layer i is dilated by ``kernel ** i``, so the receptive field grows geometrically:
    ``1 + (kernel - 1) * sum_i kernel ** i`` frames (16 for kernel 4, 2 layers).

    Attributes:
        num_experts: E, the number of mixture weights produced per frame.
        hidden: channels of the hidden layers.
        kernel: temporal kernel length of each layer (frames).
        layers: number of causal convolutions.
    """

    num_experts: int
    hidden: int = 16
    kernel: int = 4
    layers: int = 2

    @nn.compact
    def __call__(self, x, valid=None):
        """Maps ``x[B, T, F]`` to mixture logits ``[B, T, E]``.

        ``valid`` (``[B, T]`` bool, optional) marks the frames that exist; the others
        (a window's slots before an episode's first frame) are zeroed at every layer's
        input, exactly like the left padding, so a sliding window of the last
        ``receptive_field`` frames gives the same output as the whole episode.
        """
        mask = (lambda h: h) if valid is None else (lambda h: h * valid[..., None])  # noqa: E731
        h = x
        for i in range(self.layers):
            d = self.kernel ** i
            h = _CausalConv(self.hidden, self.kernel, d, name=f"conv{i}")(mask(h))
            h = nn.gelu(h)
        return nn.Dense(self.num_experts, name="logits",
                        kernel_init=nn.initializers.zeros)(h)  # uniform mixture at init

    @property
    def receptive_field(self) -> int:
        return 1 + (self.kernel - 1) * sum(self.kernel ** i for i in range(self.layers))

