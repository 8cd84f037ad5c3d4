"""The SuperPoint losses (DeTone et al. 2018, section 3.3) and the detections they are judged by.

- Detector: per 8x8 cell a 65-way cross-entropy; the target is the cell's keypoint (one drawn at
  random when the cell has several) or the dustbin (channel 64) when it has none. Cells not wholly
  inside the valid part of a warped image are left out.
- Descriptor: for every cell pair (hw of image A, h'w' of its warp B by H, or of another frame
  of the same room, ``sp_pairs``) the hinge
  ``lambda_d * s * max(0, m_p - d.d') + (1 - s) * max(0, d.d' - m_n)``, s = 1 when the warped
  centre of hw lies less than ``cell`` pixels from the centre of h'w' (``POS_RADIUS``, 7.5: under
  the identity a cell's four neighbours, exactly 8 px away, are not positives); m_p = 1, m_n = 0.2,
  lambda_d = 250
  as in the paper; averaged over the pairs whose B cell is valid.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from .xfeat import space_to_depth

CELL = 8
POS_MARGIN, NEG_MARGIN, LAMBDA_D = 1.0, 0.2, 250.0
POS_RADIUS = CELL - 0.5


def keypoint_map(points: list, h: int, w: int) -> torch.Tensor:
    """(B, 1, h, w) float32 with 1 at each (rounded) keypoint of each image's (N, 2) (x, y) array."""
    out = torch.zeros(len(points), 1, h, w)
    for b, p in enumerate(points):
        p = torch.as_tensor(p, dtype=torch.float32).reshape(-1, 2).round().long()
        ok = (p[:, 0] >= 0) & (p[:, 0] < w) & (p[:, 1] >= 0) & (p[:, 1] < h)
        p = p[ok]
        out[b, 0, p[:, 1], p[:, 0]] = 1.0
    return out


def cell_labels(kmap: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
    """(B, 1, H, W) keypoint map -> (B, H/8, W/8) class in 0..64 (64: no keypoint)."""
    cells = space_to_depth(kmap, CELL)                       # (B, 64, h, w)
    noise = torch.rand(cells.shape, generator=generator)
    score = torch.where(cells > 0, 2.0 + noise, torch.zeros_like(cells))
    dust = torch.ones_like(cells[:, :1])
    return torch.cat([score, dust], 1).argmax(1)


def cell_valid(valid: torch.Tensor) -> torch.Tensor:
    """(B, 1, H, W) valid-pixel mask -> (B, H/8, W/8) bool: the whole cell valid."""
    return space_to_depth(valid.float(), CELL).amin(1) > 0.5


def detector_loss(logits: torch.Tensor, labels: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    ce = F.cross_entropy(logits, labels, reduction="none")
    if valid is None:
        return ce.mean()
    v = valid.float()
    return (ce * v).sum() / v.sum().clamp(min=1.0)


def cell_centres(hc: int, wc: int) -> torch.Tensor:
    """(hc * wc, 2) pixel (x, y) of the cell centres, row-major."""
    ys, xs = torch.meshgrid(torch.arange(hc), torch.arange(wc), indexing="ij")
    return torch.stack([xs.reshape(-1), ys.reshape(-1)], 1).float() * CELL + (CELL - 1) / 2.0


def warp_torch(H: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:
    """(B, 3, 3) homographies applied to (N, 2) points -> (B, N, 2)."""
    p = torch.cat([pts, torch.ones(len(pts), 1)], 1)          # (N, 3)
    q = torch.einsum("bij,nj->bni", H.float(), p)
    return q[..., :2] / q[..., 2:3].clamp(min=1e-8)


def inside_t(pts: torch.Tensor, h: int, w: int) -> torch.Tensor:
    return (pts[..., 0] >= 0) & (pts[..., 0] <= w - 1) & (pts[..., 1] >= 0) & (pts[..., 1] <= h - 1)


def descriptor_loss(desc_a: torch.Tensor, desc_b: torch.Tensor, warped: torch.Tensor,
                    valid_a: torch.Tensor | None = None, valid_b: torch.Tensor | None = None
                    ) -> tuple[torch.Tensor, float]:
    """desc_a, desc_b raw (B, D, hc, wc); warped (B, hc * wc, 2): where each cell centre of A lands
    in B, in pixels (``warp_torch`` for a homography; far outside the image where it has no
    correspondence); valid_a (B, hc * wc) bool: A's cells whose correspondence is known (all when
    None); valid_b (B, hc, wc). Returns (loss, share of positive pairs)."""
    b, d, hc, wc = desc_a.shape
    da = F.normalize(desc_a.reshape(b, d, -1), dim=1)
    db = F.normalize(desc_b.reshape(b, d, -1), dim=1)
    c = cell_centres(hc, wc)
    s = (torch.cdist(warped.float(), c[None].expand(b, -1, -1)) <= POS_RADIUS).float()
    dot = torch.einsum("bdn,bdm->bnm", da, db)
    loss = LAMBDA_D * s * torch.relu(POS_MARGIN - dot) + (1 - s) * torch.relu(dot - NEG_MARGIN)
    m = torch.ones_like(loss)
    if valid_b is not None:
        m = m * valid_b.reshape(b, 1, -1).float()
    if valid_a is not None:
        m = m * valid_a.reshape(b, -1, 1).float()
    return (loss * m).sum() / m.sum().clamp(min=1.0), float((s * m).sum() / m.sum().clamp(min=1.0))


def detections(prob: torch.Tensor, threshold: float = 0.015, nms_radius: int = 4) -> list[torch.Tensor]:
    """(B, 1, H, W) keypoint probability -> per image (N, 2) (x, y) of the local maxima above ``threshold``."""
    k = 2 * nms_radius + 1
    peak = (prob == F.max_pool2d(prob, k, 1, nms_radius)) & (prob > threshold)
    return [torch.nonzero(peak[i, 0])[:, [1, 0]].float() for i in range(len(prob))]


def top_k_precision(prob: torch.Tensor, truth: list, tol: float = 4.0, nms_radius: int = 4) -> float:
    """Per image, the k strongest local maxima (k = its number of true corners): the share within
    ``tol`` px of a true corner. Independent of any threshold, so it moves from the first steps."""
    hit = n = 0
    for i, t in enumerate(truth):
        t = torch.as_tensor(t, dtype=torch.float32).reshape(-1, 2)
        if len(t) == 0:
            continue
        p = prob[i:i + 1]
        k = 2 * nms_radius + 1
        peak = (p == F.max_pool2d(p, k, 1, nms_radius)).float() * p
        flat = peak.flatten()
        idx = flat.topk(min(len(t), int((flat > 0).sum().clamp(min=1)))).indices
        w = prob.shape[-1]
        xy = torch.stack([idx % w, idx // w], 1).float()
        hit += int((torch.cdist(xy, t).min(1).values <= tol).sum())
        n += len(t)
    return hit / n if n else 0.0


def precision_recall(found: list, truth: list, tol: float = 4.0) -> tuple[float, float]:
    """Share of detections within ``tol`` px of a true corner, and of true corners with a detection."""
    tp_d = n_d = tp_t = n_t = 0
    for f, t in zip(found, truth):
        t = torch.as_tensor(t, dtype=torch.float32).reshape(-1, 2)
        n_d += len(f)
        n_t += len(t)
        if len(f) and len(t):
            dist = torch.cdist(f, t)
            tp_d += int((dist.min(1).values <= tol).sum())
            tp_t += int((dist.min(0).values <= tol).sum())
    return (tp_d / n_d if n_d else 0.0), (tp_t / n_t if n_t else 0.0)
