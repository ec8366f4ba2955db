"""Evidential loss (Sensoy, Kaplan, Kandemir 2018) and the instance losses (PyTorch).

Per pixel with one-hot target y over C classes and Dirichlet parameters alpha (S = sum alpha,
p = alpha / S):

- ``mse`` (eq. 5, the Bayes risk of the squared error; SPEC's default):
  sum_j (y_j - p_j)^2 + p_j (1 - p_j) / (S + 1)
- ``log`` (eq. 3, type-II maximum likelihood): sum_j y_j (log S - log alpha_j)
- ``digamma`` (eq. 4, the Bayes risk of the cross-entropy): sum_j y_j (psi(S) - psi(alpha_j))

plus lambda_t KL(Dir(alpha~) || Dir(1)), alpha~ = y + (1 - y) alpha (the target's evidence
removed, so only misleading evidence is penalised), lambda_t = lambda_max min(1, t / T)
(SPEC: lambda_max = 0.8, T = 100 epochs; t the 0-based epoch).

Void: the semantic head has K + 1 channels and training treats void as the (K+1)-th class of
the Dirichlet (C = K + 1), so the network learns evidence *for* void where a pixel shows none
of the K classes; at inference those pixels are marked invalid and u = K / S is computed from
the K class channels only (see ``docs/perception-network.md``). Pixels labelled ``IGNORE_ID``
(augmentation padding) contribute nothing.

Instance losses (Panoptic-DeepLab): center heatmap MSE over labelled pixels, offset L1 over
pixels of thing instances, weighted by ``center_loss_weight`` and ``offset_loss_weight``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as nnf


def evidence_to_alpha(logits: torch.Tensor) -> torch.Tensor:
    """alpha = softplus(o) + 1 (SPEC 1), elementwise."""
    return nnf.softplus(logits) + 1.0


def evidential_data_term(alpha: torch.Tensor, onehot: torch.Tensor, form: str) -> torch.Tensor:
    """Per-pixel data term; ``alpha``, ``onehot``: (N, C). Returns (N,)."""
    strength = alpha.sum(dim=1, keepdim=True)
    if form == "mse":
        p = alpha / strength
        return ((onehot - p) ** 2 + p * (1.0 - p) / (strength + 1.0)).sum(dim=1)
    if form == "log":
        return (onehot * (torch.log(strength) - torch.log(alpha))).sum(dim=1)
    if form == "digamma":
        return (onehot * (torch.digamma(strength) - torch.digamma(alpha))).sum(dim=1)
    raise ValueError(f"evidential loss form: expected mse, log or digamma, got {form!r}")


def kl_to_uniform_dirichlet(alpha: torch.Tensor) -> torch.Tensor:
    """KL(Dir(alpha) || Dir(1, ..., 1)) per row of (N, C) ``alpha``; returns (N,).

    = log Gamma(S) - log Gamma(C) - sum_k log Gamma(alpha_k)
      + sum_k (alpha_k - 1) (psi(alpha_k) - psi(S)),  S = sum_k alpha_k.
    """
    c = alpha.shape[1]
    strength = alpha.sum(dim=1)
    return (
        torch.lgamma(strength)
        - torch.lgamma(torch.tensor(float(c), dtype=alpha.dtype, device=alpha.device))
        - torch.lgamma(alpha).sum(dim=1)
        + ((alpha - 1.0) * (torch.digamma(alpha) - torch.digamma(strength)[:, None])).sum(dim=1)
    )


def kl_weight(epoch: float, max_weight: float = 0.8, anneal_epochs: int = 100) -> float:
    """lambda_t = max_weight * min(1, epoch / anneal_epochs); 0 at epoch 0 (SPEC 1)."""
    if epoch < 0:
        raise ValueError(f"epoch: expected >= 0, got {epoch}")
    if anneal_epochs < 1:
        raise ValueError(f"anneal_epochs: expected >= 1, got {anneal_epochs}")
    return float(max_weight) * min(1.0, float(epoch) / float(anneal_epochs))


def evidential_loss(
    logits: torch.Tensor,
    target: torch.Tensor,
    form: str = "mse",
    pixel_weight: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean data term and mean KL term over labelled pixels.

    logits: (B, C, H, W) raw outputs (C = K + 1 with void last); target: (B, H, W) int64 class
    index in 0..C-1, -1 = ignore; pixel_weight: optional (B, H, W) weights. The loss is
    ``data + lambda_t * kl``; both are weighted means over labelled pixels. Returns
    (data, kl); with no labelled pixel both are zero (and still part of the graph).
    """
    if logits.ndim != 4 or target.shape != (logits.shape[0], *logits.shape[2:]):
        raise ValueError(
            f"logits (B, C, H, W) and target (B, H, W) do not match: {tuple(logits.shape)} vs "
            f"{tuple(target.shape)}"
        )
    c = logits.shape[1]
    flat = logits.permute(0, 2, 3, 1).reshape(-1, c)
    t = target.reshape(-1)
    keep = t >= 0
    if t.numel() and int(t.max()) >= c:
        raise ValueError(f"target: class index {int(t.max())} >= number of channels {c}")
    w = (
        torch.ones_like(t, dtype=flat.dtype)
        if pixel_weight is None
        else pixel_weight.reshape(-1).to(flat.dtype)
    )
    flat, t, w = flat[keep], t[keep], w[keep]
    if t.numel() == 0:
        zero = logits.sum() * 0.0
        return zero, zero
    alpha = evidence_to_alpha(flat)
    onehot = nnf.one_hot(t, c).to(alpha.dtype)
    data = evidential_data_term(alpha, onehot, form)
    norm = w.sum()
    data_mean = (w * data).sum() / norm
    # computed even while lambda_t = 0 so that the logs show it
    alpha_tilde = onehot + (1.0 - onehot) * alpha
    kl_mean = (w * kl_to_uniform_dirichlet(alpha_tilde)).sum() / norm
    return data_mean, kl_mean


def center_loss(pred: torch.Tensor, target: torch.Tensor, labelled: torch.Tensor) -> torch.Tensor:
    """Mean squared error of the heatmap over labelled pixels; pred, target (B, 1, H, W),
    labelled (B, 1, H, W) bool."""
    m = labelled.to(pred.dtype)
    n = m.sum()
    if n == 0:
        return pred.sum() * 0.0
    return (((pred - target) ** 2) * m).sum() / n


def offset_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean L1 of (dy, dx) over pixels of thing instances; pred, target (B, 2, H, W),
    mask (B, 1, H, W) bool. Summed over the two components, averaged over pixels."""
    m = mask.to(pred.dtype)
    n = m.sum()
    if n == 0:
        return pred.sum() * 0.0
    return ((pred - target).abs() * m).sum() / n


@dataclass(frozen=True)
class LossWeights:
    kl_max: float = 0.8
    kl_anneal_epochs: int = 100
    center: float = 200.0
    offset: float = 0.01
    form: str = "mse"


def panoptic_loss(
    outputs: dict[str, torch.Tensor],
    batch: dict[str, torch.Tensor],
    epoch: float,
    weights: LossWeights,
) -> dict[str, torch.Tensor]:
    """All loss terms; ``total`` = evidential + lambda_t KL + w_c center + w_o offset.

    batch: ``target`` (B, H, W) int64 (-1 ignore), ``pixel_weight`` (B, H, W), ``heatmap``
    (B, 1, H, W), ``offsets`` (B, 2, H, W), ``offset_mask`` (B, 1, H, W) bool.
    """
    lam = kl_weight(epoch, weights.kl_max, weights.kl_anneal_epochs)
    data, kl = evidential_loss(
        outputs["semantic"], batch["target"], weights.form, batch.get("pixel_weight")
    )
    labelled = (batch["target"] >= 0)[:, None]
    c = center_loss(outputs["center"], batch["heatmap"], labelled)
    o = offset_loss(outputs["offset"], batch["offsets"], batch["offset_mask"])
    total = data + lam * kl + weights.center * c + weights.offset * o
    return {
        "total": total,
        "evidential": data,
        "kl": kl,
        "kl_lambda": torch.tensor(lam),
        "center": c,
        "offset": o,
    }
