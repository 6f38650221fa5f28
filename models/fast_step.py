"""The streaming side of ``ProbeNet`` in numpy (initial state and step), for the sidecar.

``ProbeNet`` (torch) is the definition; this module only re-evaluates the same arithmetic with
numpy on the same weights, either read from ``ProbeNet`` instances (``FastStep.from_nets``) or
straight from an artifact's tensors (``models/serving_probe.py``, so the sidecar never imports
torch). Two reasons: the network is tiny (about 23K parameters, a (B, 3) input and a 32-wide
LSTM), so torch's per-call dispatch costs more than the arithmetic at the batch sizes a sidecar
sees (1 robot: B = 1; a fleet: B in the hundreds to thousands); and importing torch alone holds
~190 MB of a serving process. ``tests/test_fast_step.py`` and ``tests/test_serving_probe.py``
check it against ``ProbeNet`` to 1e-5.

Initial state for B task embeddings (E)::

    z = relu(W_lang e + b_lang);  h0 = W_h0 z + b_h0;  c0 = W_c0 z + b_c0

One step for B episodes and each ensemble member (eval mode: dropout is the identity)::

    gates = x W_ih^T + h W_hh^T + (b_ih + b_hh)          # (B, 4 hidden), torch order i, f, g, o
    c1 = sigmoid(f) c + sigmoid(i) tanh(g);  h1 = sigmoid(o) tanh(c1)
    logit = W3 relu(W2 relu(W1 [h1; x] + b1) + b2) + b3
    p = mean over members of sigmoid(logit)

``sigmoid(z)`` is evaluated as ``0.5 + 0.5 tanh(z / 2)`` (exact, and never overflows). All in
float32 like the torch model; the MLP-only variant (``use_lstm=False``) skips the recurrence.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Callable, Mapping, Sequence

import numpy as np

from .config import NetConfig
from .features import NUM_FEATURES

if TYPE_CHECKING:
    from .network import ProbeNet  # torch: only the training side has it


def _sigmoid(z: np.ndarray) -> np.ndarray:
    out = np.tanh(z * np.float32(0.5))
    out *= np.float32(0.5)
    out += np.float32(0.5)
    return out


STACKED_MAX_BATCH = 64  # up to this many episodes one pass serves every member at once


def parameter_shapes(config: NetConfig) -> dict[str, tuple[int, ...]]:
    """The tensors of one ``ProbeNet(config)``'s ``state_dict``, name -> shape (how an artifact's
    weights are checked without building the torch module; a test holds it to ``state_dict``)."""
    E, H, Z, F = config.embed_dim, config.hidden, config.bottleneck, NUM_FEATURES
    if len(config.head) != 2:
        raise ValueError(f"the head has two hidden layers, got {list(config.head)}")
    h1, h2 = config.head
    return {
        "lang.0.weight": (Z, E), "lang.0.bias": (Z,),
        "to_h0.weight": (H, Z), "to_h0.bias": (H,), "to_c0.weight": (H, Z), "to_c0.bias": (H,),
        "lstm.weight_ih_l0": (4 * H, F), "lstm.weight_hh_l0": (4 * H, H),
        "lstm.bias_ih_l0": (4 * H,), "lstm.bias_hh_l0": (4 * H,),
        "head.0.weight": (h1, H + F), "head.0.bias": (h1,), "head.2.weight": (h2, h1), "head.2.bias": (h2,),
        "head.4.weight": (1, h2), "head.4.bias": (1,),
    }


def shape_mismatch(params: Mapping[str, np.ndarray], config: NetConfig) -> str | None:
    """What is wrong with one member's weights against ``parameter_shapes(config)``
    (``shapes_mismatch`` of their shapes), or None when they match."""
    return shapes_mismatch({k: tuple(np.shape(v)) for k, v in params.items()}, config)


def shapes_mismatch(got: Mapping[str, tuple[int, ...]], config: NetConfig) -> str | None:
    """What is wrong with one member's tensor shapes against ``parameter_shapes(config)``
    (missing, unexpected and mis-shaped tensors, the first three of each), or None when they
    match: the one check, which the artifact reader applies to the weights file's header before
    it reads the file (an ``ArtifactError``) and ``FastStep`` to the arrays it is given (a
    ``ValueError``)."""
    shapes = parameter_shapes(config)
    if got == shapes:
        return None
    missing = sorted(set(shapes) - set(got))
    unexpected = sorted(set(got) - set(shapes))
    wrong = sorted(k for k in set(got) & set(shapes) if got[k] != shapes[k])
    return (f"missing {missing[:3]}, unexpected {unexpected[:3]}, shape mismatch "
            f"{[(k, got[k], shapes[k]) for k in wrong[:3]]}")


class FastStep:
    """``ProbeNet``'s initial state and step for an ensemble, in numpy (weights copied at construction).

    ``members`` holds each member's ``state_dict`` as float32 numpy arrays (``parameter_shapes``);
    all members share ``config``. The members' weights are stacked along a leading axis M, so one
    batched ``matmul`` per layer serves the whole ensemble: at B = 1 the cost is the number of
    numpy calls, not the arithmetic, and stacking divides it by M."""

    def __init__(self, members: Sequence[Mapping[str, np.ndarray]], config: NetConfig) -> None:
        if not members:
            raise ValueError("an ensemble needs at least one member")
        for m, params in enumerate(members):
            wrong = shape_mismatch(params, config)
            if wrong is not None:
                raise ValueError(f"member {m}'s weights do not match the architecture ({wrong})")
        self.config = config
        self.hidden = H = config.hidden
        self.use_lstm = bool(config.use_lstm)
        self.members = len(members)

        params = [{k: np.asarray(v, np.float32) for k, v in p.items()} for p in members]

        def stack(f: Callable[[Mapping[str, np.ndarray]], np.ndarray]) -> np.ndarray:
            return np.ascontiguousarray(np.stack([f(p) for p in params]))

        self.w_lang = stack(lambda p: p["lang.0.weight"].T)  # (M, E, Z)
        self.b_lang = stack(lambda p: p["lang.0.bias"][None])  # (M, 1, Z)
        self.w_h0 = stack(lambda p: p["to_h0.weight"].T)  # (M, Z, H)
        self.b_h0 = stack(lambda p: p["to_h0.bias"][None])
        self.w_c0 = stack(lambda p: p["to_c0.weight"].T)
        self.b_c0 = stack(lambda p: p["to_c0.bias"][None])
        self.w_x = stack(lambda p: p["lstm.weight_ih_l0"].T)  # (M, 3, 4H)
        self.w_h = stack(lambda p: p["lstm.weight_hh_l0"].T)  # (M, H, 4H)
        self.b = stack(lambda p: (p["lstm.bias_ih_l0"] + p["lstm.bias_hh_l0"])[None])  # (M, 1, 4H)
        self.w1_h = stack(lambda p: p["head.0.weight"][:, :H].T)  # (M, H, h1): the head's input is [h; x]
        self.w1_x = stack(lambda p: p["head.0.weight"][:, H:].T)  # (M, 3, h1)
        self.b1 = stack(lambda p: p["head.0.bias"][None])  # (M, 1, h1)
        self.w2 = stack(lambda p: p["head.2.weight"].T)  # (M, h1, h2)
        self.b2 = stack(lambda p: p["head.2.bias"][None])  # (M, 1, h2)
        self.w3 = stack(lambda p: p["head.4.weight"].T)  # (M, h2, 1)
        self.b3 = stack(lambda p: p["head.4.bias"][None])  # (M, 1, 1)

    @classmethod
    def from_nets(cls, nets: Sequence[ProbeNet]) -> FastStep:
        """The numpy copy of torch ``ProbeNet`` members (they must share one architecture)."""
        if len({n.config for n in nets}) != 1:
            raise ValueError("an ensemble's members must share one architecture")
        members = [{k: v.detach().cpu().numpy() for k, v in n.state_dict().items()} for n in nets]
        return cls(members, nets[0].config)

    def initial_state(self, embeddings: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(h0, c0), each (M, B, hidden) float32, for (B, E) task embeddings (or one (E,))."""
        emb = np.asarray(embeddings, np.float32)
        emb = emb[None] if emb.ndim == 1 else emb
        if emb.ndim != 2 or emb.shape[1] != self.config.embed_dim:
            raise ValueError(f"task embedding has dimension {emb.shape[-1]}, the model expects {self.config.embed_dim}")
        z = np.matmul(emb, self.w_lang)  # (M, B, Z)
        z += self.b_lang
        np.maximum(z, 0, out=z)
        h0 = np.matmul(z, self.w_h0)
        h0 += self.b_h0
        c0 = np.matmul(z, self.w_c0)
        c0 += self.b_c0
        return h0, c0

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
