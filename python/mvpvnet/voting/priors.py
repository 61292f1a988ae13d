"""Single-object priors of thesis §3.4: every image shows exactly one object.

``enforce_detection`` turns a completely empty segmentation into a small detection; ``unimodal_mask``
silences the part of a mask that votes for a second, noisy object centre. Each is a separate step the
caller may skip (``Predictor(priors=...)``).
"""
from __future__ import annotations

import torch

from .options import check_options, integer, real
from .ransac import _generator, check_mask_and_field
from .stages import count_inliers, draw_hypotheses, inlier_mask, sample_pixels

__all__ = ["enforce_detection", "unimodal_mask"]


def enforce_detection(seg_logits: torch.Tensor, min_pixels: int, step: float = 0.01) -> torch.Tensor:
    """Object mask from 2-class logits, forcing a detection where the mask would be empty.

    seg_logits: (B, 2, H, W) background/object logits. The mask is object probability p > 0.5. Where an
    image's mask is completely empty, every pixel's p is raised by ``step`` repeatedly until at least
    ``min_pixels`` pixels pass (done in closed form: the smallest number of steps that lifts the
    ``min_pixels``-th most likely pixel over 0.5). Non-empty masks are returned unchanged, however small.
    min_pixels: 1 .. 2^31 - 1; step: in (0, 1]. Returns (B, H, W) bool.
    """
    if not isinstance(seg_logits, torch.Tensor) or seg_logits.ndim != 4 or seg_logits.shape[1] != 2:
        raise ValueError(
            f"seg_logits: expected a (B, 2, H, W) tensor, got {getattr(seg_logits, 'shape', type(seg_logits).__name__)}"
        )
    min_pixels = integer(min_pixels, "min_pixels", 1, 2 ** 31 - 1)
    step = real(step, "step", 0.0, 1.0, open_lo=True)
    B, _, H, W = seg_logits.shape
    logits = seg_logits.detach().float()
    prob = torch.sigmoid(logits[:, 1] - logits[:, 0]).reshape(B, H * W)  # = softmax(...)[:, 1]
    mask = prob > 0.5
    empty = ~mask.any(dim=1)
    if bool(empty.any()):
        rows = empty.nonzero()[:, 0]  # only the empty images are lifted
        p = prob[rows]
        n = min(min_pixels, H * W)
        q = torch.topk(p, n, dim=1, sorted=False).values.amin(1, keepdim=True)  # the n-th largest probability
        steps = torch.floor((0.5 - q) / step) + 1
        lifted = p + steps * step > 0.5
        # rounding can leave the n-th pixel exactly at the threshold: one more step then
        short = lifted.sum(1, keepdim=True) < n
        if bool(short.any()):
            lifted = torch.where(short, p + (steps + 1) * step > 0.5, lifted)
        mask[rows] = lifted
    return mask.reshape(B, H, W)


def unimodal_mask(
    mask: torch.Tensor,
    vector_field: torch.Tensor,
    bin_px: float = 15,
    ratio: float = 0.01,
    *,
    centre_index: int = -1,
    n_hypotheses: int = 512,
    inlier_cos: float = 0.99,
    top_cos: float = 0.95,
    max_pixels: int = 1024,
    seed: int | None = None,
    backend: str = "auto",
) -> torch.Tensor:
    """Silence the mask pixels that belong to a second, noisy object centre (thesis §3.4).

    mask: (B, H, W) bool; vector_field: (B, K, 2, H, W); ``centre_index`` picks the object-centre keypoint
    (the last one by the K = 8 FPS + centre convention). Per image:

    1. ``n_hypotheses`` RANSAC hypotheses for the centre, each with its Eq. 2.2 support (inliers at
       ``inlier_cos``);
    2. a histogram of ``bin_px`` x ``bin_px`` px bins (the image and one image size around it); a bin's
       votes are the best support among its hypotheses;
    3. the top bin, and the second: the best bin outside the 3x3 bins around the top one (one centre
       straddling a bin border is not two centres);
    4. a noisy centre is declared when the pixels supporting the second bin's best hypothesis but not
       the top one (within the looser ``top_cos``) outnumber ``ratio`` x the top's support. Counting only
       these pixels keeps scattered intersections of a single noisy field from passing the small 1 %
       ratio; the pixels of a second blob, pointing elsewhere, all count;
    5. then the pixels closer to the noisy centre than to the top hypothesis are removed.

    ``backend``: the voting stages' backend (``mvpvnet.voting.stages.BACKENDS``; "cpp" for CPU tensors).
    Ranges: ``bin_px`` 1 .. 10^4, ``ratio`` in [0, 1), 0 < ``top_cos`` <= ``inlier_cos``, ``centre_index`` in
    -K .. K - 1; n_hypotheses, inlier_cos, max_pixels and seed as for ``ransac_voting``
    (:mod:`mvpvnet.voting.options`).

    Returns the (B, H, W) bool mask (unchanged where no noisy centre was found).
    """
    check_mask_and_field(mask, vector_field)
    B, H, W = mask.shape
    K = vector_field.shape[1]
    if K == 0:
        raise ValueError("vector_field: no keypoint to take the object centre from (K = 0)")
    centre_index = integer(centre_index, "centre_index", -K, K - 1)
    bin_px = real(bin_px, "bin_px", 1.0, 1e4)  # the histogram has (3 W / bin_px) x (3 H / bin_px) bins
    ratio = real(ratio, "ratio", 0.0, 1.0, open_hi=True)
    o = check_options(n_hypotheses=n_hypotheses, inlier_cos=inlier_cos, max_pixels=max_pixels, seed=seed)
    inlier_cos = o["inlier_cos"]
    top_cos = real(top_cos, "top_cos", 0.0, inlier_cos, open_lo=True)
    dev = vector_field.device
    mask = mask.to(device=dev, dtype=torch.bool)
    gen = _generator(dev, o["seed"])
    cf = vector_field[:, centre_index][:, None]  # (B,1,2,H,W)
    with torch.no_grad():
        px = sample_pixels(mask, cf, o["max_pixels"], gen, backend)
        h, ok = draw_hypotheses(px, o["n_hypotheses"], gen, backend)  # centred px
        w = count_inliers(px, h, inlier_cos, ok, backend=backend)[:, 0].float()  # (B,N)
        h = h[:, 0]
        hi = h + px.centre[:, None]  # image px
        nbx, nby = int(-(-3 * W // bin_px)), int(-(-3 * H // bin_px))
        bx = torch.floor((hi[..., 0] + W) / bin_px).long()
        by = torch.floor((hi[..., 1] + H) / bin_px).long()
        inside = ok[:, 0] & (bx >= 0) & (bx < nbx) & (by >= 0) & (by < nby)
        w = torch.where(inside, w, torch.zeros_like(w))
        flat = by.clamp(0, nby - 1) * nbx + bx.clamp(0, nbx - 1)
        votes = torch.zeros(B, nby * nbx, device=dev).scatter_reduce_(1, flat, w, "amax")
        top_v, top = votes.max(dim=1)
        tx, ty = top % nbx, top // nbx
        gx = torch.arange(nbx, device=dev)[None, None, :]
        gy = torch.arange(nby, device=dev)[None, :, None]
        near_top = ((gx - tx[:, None, None]).abs() <= 1) & ((gy - ty[:, None, None]).abs() <= 1)
        second_v, second = votes.masked_fill(near_top.reshape(B, -1), -1.0).max(dim=1)

        def best_in(b_idx):  # (B,2) centred px of the best-supported hypothesis in bin b_idx
            i = torch.where(flat == b_idx[:, None], w, torch.full_like(w, -1.0)).argmax(1)
            return torch.gather(h, 1, i[:, None, None].expand(B, 1, 2))[:, 0]

        c_top, c_noisy = best_in(top), best_in(second)
        in_top = inlier_mask(px, c_top[:, None, None], top_cos)[:, 0, 0]  # (B,P)
        in_noisy = inlier_mask(px, c_noisy[:, None, None], inlier_cos)[:, 0, 0]
        exclusive = (in_noisy & ~in_top).sum(-1)
        top_support = count_inliers(px, c_top[:, None, None], inlier_cos)[:, 0, 0]
        noisy = (top_v > 0) & (second_v > 0) & (exclusive > ratio * top_support)

        if not bool(noisy.any()):
            return mask.clone()
        c_top, c_noisy = c_top + px.centre, c_noisy + px.centre
        u = torch.arange(W, device=dev, dtype=torch.float32)[None, None, :]  # (1,1,W)
        v = torch.arange(H, device=dev, dtype=torch.float32)[None, :, None]  # (1,H,1)

        def dist2(c):  # (B,H,W) squared distances of the pixel centres to c (B,2), separably
            return (u - c[:, 0, None, None]) ** 2 + (v - c[:, 1, None, None]) ** 2

        silence = noisy[:, None, None] & (dist2(c_noisy) < dist2(c_top))
    return mask & ~silence
