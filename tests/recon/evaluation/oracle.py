"""A second, independent implementation of the evaluation spec's formulas, for the tests.

Written from ``shared/specs/evaluation.md`` §2–§3 in the references' style:
torch tensors, masked sums divided by the valid count, the alignment through
``torch.linalg.lstsq`` and the subsampling through ``torch.nn.Upsample`` itself.
Nothing here is shared with ``recon.evaluation``.
"""

from __future__ import annotations

import numpy as np
import torch


def align(pred, gt, valid, min_depth, max_depth, max_resolution=None):
    p, g, m = (torch.as_tensor(a) for a in (pred, gt, valid))
    if max_resolution is not None:
        f = float(np.min(max_resolution / np.array(p.shape)))
        if f < 1:
            down = torch.nn.Upsample(scale_factor=f, mode="nearest")
            p, g = down(p[None].double())[0], down(g[None].double())[0]
            m = down(m[None].double())[0].bool()
    a = torch.stack([p[m].double(), torch.ones(int(m.sum()), dtype=torch.float64)], 1)
    x = torch.linalg.lstsq(a, g[m].double()[:, None]).solution[:, 0]
    s, t = float(x[0]), float(x[1])
    aligned = torch.as_tensor(pred).double() * s + t
    aligned = torch.clamp(torch.clamp(aligned, min_depth, max_depth), min=1e-6)
    return aligned.numpy(), s, t


def depth(d, g, m):
    d, g, m = torch.as_tensor(d).double(), torch.as_tensor(g).double(), torch.as_tensor(m)
    n = m.sum()

    def masked_mean(x):
        return float(torch.where(m, x, torch.zeros_like(x)).sum() / n)

    e = torch.log(torch.where(m, d, torch.ones_like(d))) - torch.log(torch.where(m, g, torch.ones_like(g)))
    ratio = torch.maximum(d / g, g / d)
    return {
        "abs_rel": masked_mean((d - g).abs() / g),
        "sq_rel": masked_mean((d - g) ** 2 / g),
        "rmse": masked_mean((d - g) ** 2) ** 0.5,
        "rmse_log": masked_mean(e**2) ** 0.5,
        "log10": masked_mean((torch.log10(d) - torch.log10(g)).abs()),
        "delta1": masked_mean((ratio < 1.25).double()),
        "delta2": masked_mean((ratio < 1.25**2).double()),
        "delta3": masked_mean((ratio < 1.25**3).double()),
        "i_rmse": masked_mean((1 / d - 1 / g) ** 2) ** 0.5,
        "silog": 100 * (masked_mean(e**2) - masked_mean(e) ** 2) ** 0.5,
    }


def normal_errors(pred_hwc, gt_hwc):
    """Errors over the pixels with nonzero GT, as the references' cosine similarity gives them."""
    p = torch.as_tensor(pred_hwc).double().reshape(-1, 3)
    g = torch.as_tensor(gt_hwc).double().reshape(-1, 3)
    keep = g.norm(dim=1) > 0
    cos = torch.nn.functional.cosine_similarity(p[keep], g[keep], dim=1)
    return (torch.rad2deg(torch.acos(torch.clamp(cos, -1, 1)))).numpy()


def normal(errors):
    n = errors.shape[0]
    out = {"mean": np.average(errors), "median": np.median(errors), "rmse": np.sqrt(np.sum(errors * errors) / n)}
    for name, t in (("a5", 5), ("a7_5", 7.5), ("a11_25", 11.25), ("a22_5", 22.5), ("a30", 30)):
        out[name] = 100.0 * np.sum(errors < t) / n
    return out
