"""The probes' shared figure: a track's in-array samples from the bound's first, pooled into ``acc``."""

import numpy as np


def add(acc: dict, name: str, shot, tr, bnd, reg) -> tuple[int, float, float, float]:
    """Add ``tr``'s samples (inside ``reg``, valid, with finite covariance and bound) to ``acc[name]``
    (summed squared errors, bound traces, samples inside the 95 % ellipsoid, samples); return this
    draw's (n, RMSE / bound, coverage, mean NEES)."""
    ok = reg & tr.valid & np.all(np.isfinite(tr.covariance[:, 0, :3]), axis=1) & np.all(np.isfinite(bnd[:, 0, :3]), axis=1)
    idx = np.flatnonzero(ok)
    e = tr.state[idx, :3] - shot.truth[idx, :3]
    p = tr.covariance[idx, :3, :3]
    nees = np.einsum("ni,ni->n", e, np.linalg.solve(p, e[..., None])[..., 0])
    bt = np.trace(bnd[idx, :3, :3], axis1=1, axis2=2)
    a = acc.setdefault(name, [0, 0, 0, 0])
    a[0] += (e ** 2).sum()
    a[1] += bt.sum()
    a[2] += (nees < 7.815).sum()
    a[3] += idx.size
    return idx.size, float(np.sqrt((e ** 2).sum() / bt.sum())), float(np.mean(nees < 7.815)), float(nees.mean())
