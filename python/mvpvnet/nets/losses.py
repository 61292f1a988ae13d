"""PVNet training targets and loss (thesis §2.4): unit vector field to the keypoints + 2-class segmentation.

Pixel convention (shared with ``mvpvnet.voting.ransac``): pixel (row i, column j) has its centre at (u, v) = (j, i)
in pixels, u right, v down.
"""
from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F

__all__ = ["LossTerms", "vector_field_target", "pvnet_loss"]


class LossTerms(NamedTuple):
    """Scalar loss tensors: ``total = seg + vector_field``."""

    total: torch.Tensor
    seg: torch.Tensor
    vector_field: torch.Tensor


def _check_mask_keypoints(mask, keypoints_2d):
    if not isinstance(mask, torch.Tensor) or mask.ndim != 4:
        raise ValueError(f"mask: expected a (B, V, H, W) tensor, got {getattr(mask, 'shape', type(mask).__name__)}")
    if not isinstance(keypoints_2d, torch.Tensor) or keypoints_2d.ndim != 4 or keypoints_2d.shape[-1] != 2:
        raise ValueError(
            f"keypoints_2d: expected a (B, V, K, 2) tensor, got {getattr(keypoints_2d, 'shape', type(keypoints_2d).__name__)}"
        )
    if keypoints_2d.shape[:2] != mask.shape[:2]:
        raise ValueError(
            f"keypoints_2d: batch/view dims {tuple(keypoints_2d.shape[:2])} do not match mask {tuple(mask.shape[:2])}"
        )


def vector_field_target(mask: torch.Tensor, keypoints_2d: torch.Tensor) -> torch.Tensor:
    """Unit vectors from every object pixel to every keypoint; zero outside the mask.

    mask: (B, V, H, W) bool (or 0/1) object mask. keypoints_2d: (B, V, K, 2) keypoints (u, v) in px; they may
    lie outside the image. Returns float32 (B, V, K, 2, H, W) (dx, dy); a pixel exactly on a keypoint gets 0.
    """
    _check_mask_keypoints(mask, keypoints_2d)
    B, V, H, W = mask.shape
    dev = keypoints_2d.device
    v_coord = torch.arange(H, device=dev, dtype=torch.float32).view(1, 1, 1, H, 1)
    u_coord = torch.arange(W, device=dev, dtype=torch.float32).view(1, 1, 1, 1, W)
    kp = keypoints_2d.float()
    dx = kp[..., 0, None, None] - u_coord  # (B,V,K,H,W)
    dy = kp[..., 1, None, None] - v_coord
    norm = torch.sqrt(dx * dx + dy * dy)
    inv = torch.where(norm > 1e-6, 1.0 / norm.clamp_min(1e-6), torch.zeros_like(norm))
    field = torch.stack([dx * inv, dy * inv], dim=3)  # (B,V,K,2,H,W)
    return field * mask.to(field.dtype)[:, :, None, None]


def pvnet_loss(output, mask: torch.Tensor, keypoints_2d: torch.Tensor) -> LossTerms:
    """PVNet loss for each view: smooth-L1 on the masked vector field / (mask pixels x 2K) + 2-class CE.

    output: ``PVNetOutput`` (or a (seg, vector_field) pair) with seg (B,V,2,H,W) logits and vector_field
    (B,V,K,2,H,W). mask: (B,V,H,W) bool ground-truth object mask. keypoints_2d: (B,V,K,2) px.
    Per sample and view the vector term is the summed smooth-L1 (beta 1) over mask pixels divided by
    (mask pixels x 2K) (a view with an empty mask contributes 0), the seg term is the mean pixel
    cross-entropy; terms are weighted 1:1, summed over views and averaged over the batch.
    """
    seg, vector_field = output[0], output[1]
    _check_mask_keypoints(mask, keypoints_2d)
    B, V, H, W = mask.shape
    K = keypoints_2d.shape[2]
    if seg.shape != (B, V, 2, H, W):
        raise ValueError(f"output.seg: expected shape {(B, V, 2, H, W)}, got {tuple(seg.shape)}")
    if vector_field.shape != (B, V, K, 2, H, W):
        raise ValueError(f"output.vector_field: expected shape {(B, V, K, 2, H, W)}, got {tuple(vector_field.shape)}")
    m = mask.bool()
    target = vector_field_target(m, keypoints_2d)
    weight = m.to(vector_field.dtype)[:, :, None, None]
    vf = F.smooth_l1_loss(vector_field.float() * weight, target, reduction="none", beta=1.0)
    n_pix = m.sum(dim=(2, 3)).clamp_min(1).to(vf.dtype)  # (B,V)
    vf_term = vf.sum(dim=(2, 3, 4, 5)) / (n_pix * 2 * K)  # (B,V)
    ce = F.cross_entropy(seg.float().reshape(B * V, 2, H, W), m.long().reshape(B * V, H, W), reduction="none")
    seg_term = ce.reshape(B, V, H * W).mean(dim=2)  # (B,V)
    seg_loss = seg_term.sum(dim=1).mean()
    vf_loss = vf_term.sum(dim=1).mean()
    return LossTerms(seg_loss + vf_loss, seg_loss, vf_loss)
