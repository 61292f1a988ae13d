"""The object locator: a linear read-out of PVNet's own 1/4-resolution decoder features that says where the
network's segmentation will find the object, so that the rest of the decoder -- most of a CPU network's
arithmetic -- runs only in a window around it (:func:`mvpvnet.predict.windows.located_groups`).

It is fitted after training by distillation (:func:`fit_locator`): on images the network has seen, the target of
each 4 x 4 cell is the network's own object probability there, so no labels are needed and it learns the
network's answer, not the ground truth. Stored in checkpoints as ``locator`` (:meth:`Locator.to_dict`).
"""
from __future__ import annotations

import math
from typing import Iterable, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["Locator", "fit_locator", "locator_prob"]

CELL_PX = 4            # the decoder features' stride
NEGATIVES_PER_POSITIVE = 8


class Locator(NamedTuple):
    """P(object) per 4 x 4 cell = sigmoid(weight . f4s + bias); weight (d4,) float, bias float."""
    weight: np.ndarray
    bias: float

    def to_dict(self) -> dict:
        return {"weight": [float(v) for v in self.weight], "bias": float(self.bias)}

    @classmethod
    def from_dict(cls, value, name: str = "locator", channels: int | None = None) -> "Locator":
        """Check and read a ``to_dict`` form, or a Locator (``channels``: the network's d4, when known)."""
        if isinstance(value, cls):
            value = value.to_dict()
        try:
            weight = np.asarray(value["weight"], np.float64)
            bias = float(value["bias"])
        except (TypeError, KeyError, ValueError):
            raise ValueError(f"{name}: expected {{weight: [numbers], bias: number}}, got {value!r:.80}") from None
        if weight.ndim != 1 or not len(weight) or not np.all(np.isfinite(weight)) or not math.isfinite(bias):
            raise ValueError(f"{name}: weight must be a non-empty list of finite numbers and bias finite")
        if channels is not None and len(weight) != channels:
            raise ValueError(f"{name}: {len(weight)} weights, but the network's 1/4-resolution features have "
                             f"{channels} channels")
        return cls(weight, bias)


def locator_prob(locator: Locator, f4s: torch.Tensor) -> torch.Tensor:
    """(B, h, w) object probability of each cell of the features f4s (B, d4, h, w)."""
    w = torch.as_tensor(locator.weight, dtype=f4s.dtype, device=f4s.device)
    return torch.sigmoid(torch.einsum("bchw,c->bhw", f4s, w) + locator.bias)


def _network_prob(net, x2s, f4s, xp) -> torch.Tensor:
    """(B, h, w): the network's object probability averaged over each cell (over its views: the largest)."""
    out = net.split_outputs(net.decode(x2s, f4s, xp))
    prob = torch.softmax(out.seg.float(), 2)[:, :, 1].amax(1)
    return F.avg_pool2d(prob[:, None], CELL_PX)[:, 0]


def fit_locator(net, inputs: Iterable[torch.Tensor], seed: int = 0, steps: int = 200) -> Locator:
    """Fit a :class:`Locator` to ``net`` (a PVNet in eval mode) on ``inputs``: (n, 3*views, H, W) ImageNet-normalised
    images it was trained on. Every cell the network calls mostly object is kept, and ``NEGATIVES_PER_POSITIVE``
    times as many other cells, drawn at random; a logistic regression (L-BFGS) on the cells' features fits their
    network probabilities. ValueError when the network finds the object in none of them."""
    rng = np.random.default_rng(seed)
    feats, targets = [], []
    with torch.inference_mode():
        for x in inputs:
            x2s, f4s, xp = net.encode(x)
            target = _network_prob(net, x2s, f4s, xp)
            f = f4s.float().permute(0, 2, 3, 1).reshape(-1, f4s.shape[1]).cpu().numpy()
            t = target.reshape(-1).cpu().numpy()
            pos = np.flatnonzero(t > 0.5)
            neg = np.flatnonzero(t <= 0.5)
            take = rng.choice(len(neg), min(len(neg), NEGATIVES_PER_POSITIVE * max(len(pos), 1)), replace=False)
            keep = np.concatenate([pos, neg[take]])
            feats.append(f[keep])
            targets.append(t[keep])
    if not feats or not any((t > 0.5).any() for t in targets):
        raise ValueError("inputs: the network finds the object in none of them; a locator needs images it segments")
    X = torch.from_numpy(np.concatenate(feats)).double()
    y = torch.from_numpy(np.concatenate(targets)).double()
    mu, sd = X.mean(0), X.std(0).clamp_min(1e-6)
    Z = (X - mu) / sd
    w = torch.zeros(X.shape[1], dtype=torch.float64, requires_grad=True)
    b = torch.zeros((), dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([w, b], max_iter=steps, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        # a little L2 keeps the weights finite where the cells are separable
        loss = F.binary_cross_entropy_with_logits(Z @ w + b, y) + 1e-4 * (w * w).sum()
        loss.backward()
        return loss

    with torch.enable_grad():
        opt.step(closure)
    w_raw = (w / sd).detach()
    return Locator(w_raw.numpy(), float(b.detach() - (w_raw * mu).sum()))
