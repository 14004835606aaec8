"""The coarse stage's ordinal ranking losses: lane patches against rank prompts (language), against
each other across views (intramodal), and the distance-weighted cosine term."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def _rank_hinge(similarity: Tensor, margin: float = 0.0, reduction: str = "mean") -> Tensor:
    """Sum_i sum_{i' < i} max(0, s[i', i] - s[i, i] + margin) per lane, then the mean over lanes
    (``reduction="mean"``) or their sum (``"sum"``).

    ``similarity`` is (L, N, N) with s[l, i, j] the similarity of patch i with target j; target i
    belongs to patch i, and every patch above (i' < i, farther away) must be less similar to it.
    """
    if similarity.ndim != 3 or similarity.shape[1] != similarity.shape[2]:
        raise ValueError(f"similarity must be (L, N, N), got {tuple(similarity.shape)}")
    if reduction not in ("mean", "sum"):
        raise ValueError(f"reduction={reduction!r}: mean or sum")
    if similarity.shape[0] == 0:
        return similarity.sum()  # no lanes: zero, still part of the graph
    own = similarity.diagonal(dim1=1, dim2=2)  # (L, N): s[i, i]
    n = own.shape[1]
    above = torch.ones(n, n, dtype=torch.bool, device=own.device).triu(
        diagonal=1
    )  # [i', i]: i' < i
    hinge = (similarity - own.unsqueeze(1) + margin).clamp(min=0)  # [l, i', i]
    per_lane = (hinge * above).sum(dim=(1, 2))
    return per_lane.mean() if reduction == "mean" else per_lane.sum()


def language_rank_loss(
    patch_feats: Tensor, text_feats: Tensor, logit_scale: float, reduction: str = "mean"
) -> Tensor:
    """The coarse stage's language-guided ranking loss L_c.

    With f_i L2-normalised and s[i, j] = logit_scale * <f_i, T_j>, the sum over patches i and
    farther patches i' < i of max(0, s[i', i] - s[i, i]), summed per lane, then averaged over the
    lanes (``reduction="mean"``) or summed (``"sum"``: the authors divide the sum by the number of
    images).

    Args:
        patch_feats: (L, N, D) features of N patches per lane, farthest first.
        text_feats: (N, D) rank prompt features, prompt i describing patch i, used as given:
            unit rows (the paper), or the authors' unit rows divided by the matrix's Frobenius
            norm.
        logit_scale: the similarity scale (1 / 0.07, CLIP's initial one; the authors' 100).
        reduction: "mean" or "sum" over lanes.

    Returns:
        A scalar tensor.
    """
    f = F.normalize(patch_feats, dim=-1)
    return _rank_hinge(logit_scale * torch.einsum("lid,jd->lij", f, text_feats), 0.0, reduction)


def intramodal_rank_loss(feats: Tensor, feats_other_view: Tensor, margin: float = 0.0) -> Tensor:
    """The coarse stage's intramodal ranking loss L_i, across two views of the same patches.

    With s[i, j] = <f_i, f'_j> (both L2-normalised; f' from the second view), the sum over i and
    i' < i of max(0, s[i', i] - s[i, i] + margin), summed per lane, averaged over lanes.

    Args:
        feats, feats_other_view: (L, N, D) features of the same patches in two photometrically
            different views.
        margin: added inside the hinge (0 in the paper).
    """
    f, g = F.normalize(feats, dim=-1), F.normalize(feats_other_view, dim=-1)
    return _rank_hinge(torch.einsum("lid,ljd->lij", f, g), margin)


def distance_weighted_cosine_loss(feats: Tensor) -> Tensor:
    """The authors' L_i: (1 / N^2) sum_{i, j} |i - j| / (N - 1) * cos(f_i, f_j) within one view,
    per lane, averaged over lanes; it pushes patches apart the further apart their ranks are.

    Args:
        feats: (L, N, D) patch features, N >= 2.
    """
    n = feats.shape[1]
    if n < 2:
        raise ValueError(f"need at least 2 patches per lane, got {n}")
    f = F.normalize(feats, dim=-1)
    ranks = torch.arange(n, device=feats.device, dtype=feats.dtype)
    weight = (ranks[:, None] - ranks[None, :]).abs() / (n - 1)
    cosine = torch.einsum("lid,ljd->lij", f, f)
    if feats.shape[0] == 0:
        return cosine.sum()
    return ((cosine * weight).sum(dim=(1, 2)) / n**2).mean()
