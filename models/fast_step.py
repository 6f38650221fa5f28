"""The streaming step of ``ProbeNet`` in numpy, for the sidecar's hot path.

``ProbeNet.step`` (torch) is the definition; this module only re-evaluates the same arithmetic
with numpy on weights read from the ``ProbeNet`` instances, because the network is tiny (about
23K parameters, a (B, 3) input and a 32-wide LSTM) and torch's per-call dispatch costs more than
the arithmetic itself at the batch sizes a sidecar sees (1 robot: B = 1; a fleet: B in the
hundreds to thousands). ``tests/test_fast_step.py`` checks it against ``ProbeNet.step`` to 1e-5.

One step for B episodes and each ensemble member (eval mode: dropout is the identity)::

    gates = x W_ih^T + h W_hh^T + (b_ih + b_hh)          # (B, 4 hidden), torch order i, f, g, o
    c1 = sigmoid(f) c + sigmoid(i) tanh(g);  h1 = sigmoid(o) tanh(c1)
    logit = W3 relu(W2 relu(W1 [h1; x] + b1) + b2) + b3
    p = mean over members of sigmoid(logit)

``sigmoid(z)`` is evaluated as ``0.5 + 0.5 tanh(z / 2)`` (exact, and never overflows). All in
float32 like the torch model; the MLP-only variant (``use_lstm=False``) skips the recurrence.
"""

from __future__ import annotations

import numpy as np


def _sigmoid(z: np.ndarray) -> np.ndarray:
    out = np.tanh(z * np.float32(0.5))
    out *= np.float32(0.5)
    out += np.float32(0.5)
    return out


STACKED_MAX_BATCH = 64  # up to this many episodes one pass serves every member at once


def _np(t) -> np.ndarray:
    return t.detach().cpu().numpy().astype(np.float32, copy=True)


class FastStep:
    """``ProbeNet.step`` for an ensemble of nets, in numpy (weights copied at construction).

    The members' weights are stacked along a leading axis M, so one batched ``matmul`` per layer
    serves the whole ensemble: at B = 1 the cost is the number of numpy calls, not the
    arithmetic, and stacking divides it by M."""

    def __init__(self, nets) -> None:
        if len({(bool(n.config.use_lstm), n.config.hidden) for n in nets}) != 1:
            raise ValueError("an ensemble's members must share use_lstm and hidden")
        self.hidden = H = nets[0].config.hidden
        self.use_lstm = bool(nets[0].config.use_lstm)

        def stack(f) -> np.ndarray:
            return np.ascontiguousarray(np.stack([f(n) for n in nets]))

        w1 = [_np(n.head[0].weight) for n in nets]  # (h1, H + 3): the head's input is [h; x]
        self.w_x = stack(lambda n: _np(n.lstm.weight_ih_l0).T)  # (M, 3, 4H)
        self.w_h = stack(lambda n: _np(n.lstm.weight_hh_l0).T)  # (M, H, 4H)
        self.b = stack(lambda n: (_np(n.lstm.bias_ih_l0) + _np(n.lstm.bias_hh_l0))[None])  # (M, 1, 4H)
        self.w1_h = np.ascontiguousarray(np.stack([w[:, :H].T for w in w1]))  # (M, H, h1)
        self.w1_x = np.ascontiguousarray(np.stack([w[:, H:].T for w in w1]))  # (M, 3, h1)
        self.b1 = stack(lambda n: _np(n.head[0].bias)[None])  # (M, 1, h1)
        self.w2 = stack(lambda n: _np(n.head[2].weight).T)  # (M, h1, h2)
        self.b2 = stack(lambda n: _np(n.head[2].bias)[None])  # (M, 1, h2)
        self.w3 = stack(lambda n: _np(n.head[4].weight).T)  # (M, h2, 1)
        self.b3 = stack(lambda n: _np(n.head[4].bias)[None])  # (M, 1, 1)
        self.members = len(nets)

    def logits(self, x: np.ndarray, h: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(logits (M, B), h1, c1 (M, B, hidden)) for float32 x (B, 3) and states (M, B, hidden)."""
        if self.members == 1 or len(x) <= STACKED_MAX_BATCH:
            return self._logits(x, h, c, slice(None))
        # Large batches: member by member, so each member's (B, 4H) gates stay in cache
        # (measured 2x faster at B = 1,000 with 3 members than one stacked pass).
        parts = [self._logits(x, h[m], c[m], m) for m in range(self.members)]
        return tuple(np.stack(a) for a in zip(*parts))

    def _logits(self, x: np.ndarray, h: np.ndarray, c: np.ndarray, members: slice | int):
        """The step for the members selected (a slice: stacked arrays; an int: one member, 2-D)."""
        H = self.hidden
        if self.use_lstm:
            gates = np.matmul(x, self.w_x[members])  # (M, B, 4H), or (B, 4H) for one member
            gates += np.matmul(h, self.w_h[members])
            gates += self.b[members]
            sig = _sigmoid(gates)  # i, f, o used as sigmoids; g as tanh below
            g = np.tanh(gates[..., 2 * H : 3 * H])
            c1 = sig[..., H : 2 * H] * c
            c1 += sig[..., :H] * g
            h1 = np.tanh(c1)
            h1 *= sig[..., 3 * H :]
        else:
            h1, c1 = h, c
        z = np.matmul(h1, self.w1_h[members])
        z += np.matmul(x, self.w1_x[members])
        z += self.b1[members]
        np.maximum(z, 0, out=z)
        z2 = np.matmul(z, self.w2[members])
        z2 += self.b2[members]
        np.maximum(z2, 0, out=z2)
        logit = np.matmul(z2, self.w3[members])
        logit += self.b3[members]
        return logit[..., 0], h1, c1

    def step(self, x: np.ndarray, h: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Normalised features x (B, 3) and states (M, B, hidden) -> (p (B,) float64, h1, c1 as (M, B, hidden))."""
        x = np.ascontiguousarray(x, dtype=np.float32)
        h = np.asarray(h, dtype=np.float32)
        c = np.asarray(c, dtype=np.float32)
        logit, h1, c1 = self.logits(x, h, c)
        p = _sigmoid(logit)
        p = p[0] if self.members == 1 else np.mean(p, axis=0, dtype=np.float32)
        return p.astype(np.float64), h1, c1
