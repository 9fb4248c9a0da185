"""The refinement operators the paper compares diffusion with (Table "refinement strategies").

Both read the same condition as the diffusion U-Net, Cat(C', [left], norm(D_ini)) [N, h, w, Cc]
(norm(D_ini) last), and return refined maps in the normalised space norm(D) = 2 D / max_disp - 1:

CNN (one feed-forward residual update):
    r = conv3x3(relu(conv3x3(relu(conv3x3(x)))))      (the last conv zero-initialised)
    y = norm(D_ini) + r
ConvGRU (RAFT-Stereo's update block, four updates of a hidden state):
    h_0 = tanh(conv3x3(x));  y_0 = norm(D_ini)
    for t = 1..T:  in_t = Cat(x, y_{t-1})
        z = sigmoid(conv([h, in_t]));  r = sigmoid(conv([h, in_t]))
        q = tanh(conv([r * h, in_t]));  h = (1 - z) h + z q
        y_t = y_{t-1} + conv3x3(relu(conv3x3(h)))        (the last conv zero-initialised)
    returns y_1 .. y_T (each one is trained, RAFT's weighting; see train_step)

Zero-initialised last convs make every operator start as the identity (refined = initial),
as the diffusion U-Net does.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax.numpy as jnp

REFINEMENTS = ("diffusion", "none", "cnn", "convgru")
CONVGRU_UPDATES = 4
# RAFT's weight of update t of T in the loss: GAMMA^(T - t) (RAFT-Stereo uses 0.9).
CONVGRU_GAMMA = 0.9


def _conv(features, name, dtype, zero=False):
    kw = {"kernel_init": nn.initializers.zeros} if zero else {}
    return nn.Conv(features, (3, 3), padding="SAME", dtype=dtype, name=name, **kw)


class CNNRefiner(nn.Module):
    channels: int = 32
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, cond):
        x = cond.astype(self.dtype)
        h = nn.relu(_conv(self.channels, "conv0", self.dtype)(x))
        h = nn.relu(_conv(self.channels, "conv1", self.dtype)(h))
        r = _conv(1, "out", jnp.float32, zero=True)(h)[..., 0]
        return cond[..., -1] + r


class ConvGRUCell(nn.Module):
    hidden: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, h, x):
        hx = jnp.concatenate([h, x], axis=-1)
        z = nn.sigmoid(_conv(self.hidden, "convz", self.dtype)(hx))
        r = nn.sigmoid(_conv(self.hidden, "convr", self.dtype)(hx))
        q = jnp.tanh(_conv(self.hidden, "convq", self.dtype)(
            jnp.concatenate([r * h, x], axis=-1)))
        return (1.0 - z) * h + z * q


class ConvGRURefiner(nn.Module):
    hidden: int = 32
    updates: int = CONVGRU_UPDATES
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, cond):
        """cond [N, h, w, Cc] -> [T, N, h, w]: the map after each update."""
        x = cond.astype(self.dtype)
        h = jnp.tanh(_conv(self.hidden, "init", self.dtype)(x))
        y = cond[..., -1].astype(jnp.float32)
        cell = ConvGRUCell(self.hidden, self.dtype, name="gru")
        head0 = _conv(self.hidden, "head0", self.dtype)
        head1 = _conv(1, "head1", jnp.float32, zero=True)
        outs = []
        for _ in range(self.updates):
            h = cell(h, jnp.concatenate([x, y[..., None].astype(self.dtype)], axis=-1))
            y = y + head1(nn.relu(head0(h)))[..., 0]
            outs.append(y)
        return jnp.stack(outs)


def update_weights(n: int, gamma: float = CONVGRU_GAMMA) -> tuple:
    """RAFT's loss weights of n updates, gamma^(n - t) for t = 1..n (the last weighs 1)."""
    return tuple(float(gamma ** (n - t)) for t in range(1, n + 1))
