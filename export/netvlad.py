"""NetVLAD (Arandjelovic et al., CVPR 2016) and the k-means that initialises it.

For local features x_i (L2-normalised, D-dim) and K centroids c_k, soft assignment
a_k(x_i) = softmax_k(w_k . x_i + b_k); V(k) = sum_i a_k(x_i) (x_i - c_k); each V(k) is
L2-normalised (intra-normalisation), then the flattened K*D vector is L2-normalised.
Initialisation from centroids: w_k = 2 alpha c_k, b_k = -alpha ||c_k||^2, with alpha chosen so that
the nearest centroid takes ~100x the weight of the second nearest on average (the paper's choice).
Optional ``Whitening``: a learned linear map initialised by PCA-whitening, then L2.
"""
from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn


class NetVLAD(nn.Module):
    def __init__(self, dim: int, clusters: int = 64):
        super().__init__()
        self.dim, self.clusters = dim, clusters
        self.assign = nn.Conv2d(dim, clusters, 1, bias=True)
        self.centroids = nn.Parameter(torch.randn(clusters, dim, generator=torch.Generator().manual_seed(0)) * 0.1)

    @property
    def out_dim(self) -> int:
        return self.dim * self.clusters

    @torch.no_grad()
    def init_from_centroids(self, centroids: torch.Tensor, features: torch.Tensor) -> float:
        """Set centroids and the assignment conv from k-means centres; ``features`` (N, D)
        normalised sample used to choose alpha. Returns alpha."""
        c = F.normalize(torch.as_tensor(centroids, dtype=torch.float32), dim=1)
        f = F.normalize(torch.as_tensor(features, dtype=torch.float32), dim=1)
        d2 = torch.cdist(f, c).pow(2)
        two = torch.topk(d2, 2, dim=1, largest=False).values
        gap = float((two[:, 1] - two[:, 0]).mean())
        alpha = -math.log(0.01) / max(gap, 1e-6)
        self.centroids.copy_(c)
        self.assign.weight.copy_((2.0 * alpha * c)[:, :, None, None])
        self.assign.bias.copy_(-alpha * (c * c).sum(1))
        return alpha

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, D, H, W) local features -> (B, K*D) descriptor."""
        x = F.normalize(x, p=2.0, dim=1)
        a = torch.softmax(self.assign(x), dim=1).flatten(2)          # B, K, N
        xf = x.flatten(2)                                             # B, D, N
        v = torch.bmm(a, xf.transpose(1, 2)) - a.sum(2, keepdim=True) * self.centroids[None]  # B, K, D
        v = F.normalize(v, p=2.0, dim=2)
        return F.normalize(v.flatten(1), p=2.0, dim=1)


class Whitening(nn.Module):
    """Linear D -> d, initialised as PCA-whitening of a descriptor sample, then L2-normalised."""

    def __init__(self, din: int, dout: int):
        super().__init__()
        if not 1 <= dout <= din:
            raise ValueError(f"whitening to {dout} dims from {din}")
        self.fc = nn.Linear(din, dout)

    @torch.no_grad()
    def init_pca(self, descs: torch.Tensor, eps: float = 1e-6) -> None:
        x = torch.as_tensor(descs, dtype=torch.float64)
        n = x.shape[0]
        if n <= self.fc.out_features:
            raise ValueError(f"PCA-whitening to {self.fc.out_features} dims needs more than that many "
                             f"descriptors, got {n} (use fewer dims or more frames)")
        mu = x.mean(0)
        xc = x - mu
        # eigenvectors of the covariance through the SVD of the (n x D) centred data
        _, s, vt = torch.linalg.svd(xc, full_matrices=False)
        lam = s[: self.fc.out_features] ** 2 / max(n - 1, 1)
        w = vt[: self.fc.out_features] / torch.sqrt(lam + eps)[:, None]
        self.fc.weight.copy_(w.float())
        self.fc.bias.copy_((-w @ mu).float())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.normalize(self.fc(x), p=2.0, dim=1)


def kmeans(x: np.ndarray | torch.Tensor, k: int, iters: int = 30, seed: int = 0) -> torch.Tensor:
    """Spherical-ish k-means (Lloyd, Euclidean on the given rows) with k-means++ seeding; seeded.
    Returns (k, D) centres."""
    x = torch.as_tensor(np.asarray(x), dtype=torch.float32)
    n = x.shape[0]
    if n < k:
        raise ValueError(f"k-means with {k} clusters needs at least {k} features, got {n}")
    g = torch.Generator().manual_seed(seed)
    centres = [x[torch.randint(n, (1,), generator=g)].squeeze(0)]
    d2 = ((x - centres[0]) ** 2).sum(1)
    for _ in range(1, k):
        p = d2 / d2.sum().clamp_min(1e-12)
        i = torch.multinomial(p, 1, generator=g)
        centres.append(x[i].squeeze(0))
        d2 = torch.minimum(d2, ((x - x[i]) ** 2).sum(1))
    c = torch.stack(centres)
    for _ in range(iters):
        # direct (not matrix-product) distances: each one independent of thread scheduling, so an
        # argmin tie never flips between runs on a loaded machine
        lab = torch.cdist(x, c, compute_mode="donot_use_mm_for_euclid_dist").argmin(1)
        new = torch.zeros_like(c).index_add_(0, lab, x)
        cnt = torch.bincount(lab, minlength=k).float()
        empty = cnt == 0
        new = new / cnt.clamp_min(1)[:, None]
        new[empty] = c[empty]
        if torch.allclose(new, c, atol=1e-6):
            c = new
            break
        c = new
    return c
