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

from dataclasses import dataclass

import numpy as np


def _sigmoid(z: np.ndarray) -> np.ndarray:
    out = np.tanh(z * np.float32(0.5))
    out *= np.float32(0.5)
    out += np.float32(0.5)
    return out


@dataclass
class _Member:
    use_lstm: bool
    w_x: np.ndarray  # (3, 4H): W_ih^T
    w_h: np.ndarray  # (H, 4H): W_hh^T
    b: np.ndarray  # (4H,): b_ih + b_hh
    w1_h: np.ndarray  # (H, h1): the head's first layer, hidden part
    w1_x: np.ndarray  # (3, h1): the head's first layer, feature part
    b1: np.ndarray
    w2: np.ndarray  # (h1, h2)
    b2: np.ndarray
    w3: np.ndarray  # (h2,)
    b3: np.float32


def _np(t) -> np.ndarray:
    return t.detach().cpu().numpy().astype(np.float32, copy=True)


class FastStep:
    """``ProbeNet.step`` for an ensemble of nets, in numpy (weights copied at construction)."""

    def __init__(self, nets) -> None:
        self.members: list[_Member] = []
        for net in nets:
            hidden = net.config.hidden
            lin1, lin2, lin3 = net.head[0], net.head[2], net.head[4]
            w1 = _np(lin1.weight)  # (h1, H + 3): input is [h; x]
            lstm = net.lstm
            self.members.append(_Member(
                use_lstm=bool(net.config.use_lstm),
                w_x=np.ascontiguousarray(_np(lstm.weight_ih_l0).T),
                w_h=np.ascontiguousarray(_np(lstm.weight_hh_l0).T),
                b=_np(lstm.bias_ih_l0) + _np(lstm.bias_hh_l0),
                w1_h=np.ascontiguousarray(w1[:, :hidden].T),
                w1_x=np.ascontiguousarray(w1[:, hidden:].T),
                b1=_np(lin1.bias),
                w2=np.ascontiguousarray(_np(lin2.weight).T),
                b2=_np(lin2.bias),
                w3=np.ascontiguousarray(_np(lin3.weight)[0]),
                b3=np.float32(_np(lin3.bias)[0]),
            ))
        self.hidden = nets[0].config.hidden

    def member_step(self, m: int, x: np.ndarray, h: np.ndarray, c: np.ndarray):
        """(logit (B,), h1, c1) of member m for float32 x (B, 3), h and c (B, hidden)."""
        mb = self.members[m]
        H = self.hidden
        if mb.use_lstm:
            gates = x @ mb.w_x
            gates += h @ mb.w_h
            gates += mb.b
            sig = _sigmoid(gates)  # i, f, o used as sigmoids; g as tanh below
            g = np.tanh(gates[:, 2 * H : 3 * H])
            c1 = sig[:, H : 2 * H] * c
            c1 += sig[:, :H] * g
            h1 = np.tanh(c1)
            h1 *= sig[:, 3 * H :]
        else:
            h1, c1 = h, c
        z = h1 @ mb.w1_h
        z += x @ mb.w1_x
        z += mb.b1
        np.maximum(z, 0, out=z)
        z2 = z @ mb.w2
        z2 += mb.b2
        np.maximum(z2, 0, out=z2)
        logit = z2 @ mb.w3
        logit += mb.b3
        return logit, h1, c1

    def step(self, x: np.ndarray, h: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Normalised features x (B, 3) and states (M, B, hidden) -> (p (B,) float64, h1, c1 as (M, B, hidden))."""
        x = np.ascontiguousarray(x, dtype=np.float32)
        h = np.asarray(h, dtype=np.float32)
        c = np.asarray(c, dtype=np.float32)
        if len(self.members) == 1:
            logit, h1, c1 = self.member_step(0, x, h[0], c[0])
            return _sigmoid(logit).astype(np.float64), h1[None], c1[None]
        ps, hs, cs = [], [], []
        for m in range(len(self.members)):
            logit, h1, c1 = self.member_step(m, x, h[m], c[m])
            ps.append(_sigmoid(logit))
            hs.append(h1)
            cs.append(c1)
        return np.mean(ps, axis=0, dtype=np.float32).astype(np.float64), np.stack(hs), np.stack(cs)
