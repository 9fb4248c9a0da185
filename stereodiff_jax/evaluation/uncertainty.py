"""How good is an uncertainty map? Sparsification curves, AUSE and rank correlation.

Convention (as in the optical-flow / depth uncertainty literature, Ilg et al. 2018, Poggi et
al. 2020): sort the valid pixels by uncertainty, most uncertain first; remove the first
fraction f of them and compute the error metric on the rest, for f = 0, 1/100, ..., 99/100.
The oracle curve does the same with the true error as the ranking, so no ranking can lie
below it. AUSE (area under the sparsification error) is the area between the two curves
over f (trapezoidal, f in [0, 0.99]), in the metric's own unit: px for EPE, a fraction for
bad-3. The oracle's AUSE is 0; a ranking that carries no information scores about
(metric on all pixels - mean of the oracle curve) x 0.99.

Everything here is NumPy; it knows nothing about models.
"""

from __future__ import annotations

from typing import Mapping, Optional

import numpy as np

FRACTIONS = np.arange(100) / 100.0
METRICS = ("epe", "bad_3px")


def _per_pixel(metric: str, abs_err: np.ndarray) -> np.ndarray:
    if metric == "epe":
        return abs_err
    if metric == "bad_3px":
        return (abs_err > 3.0).astype(np.float64)
    raise ValueError(f"metric must be one of {METRICS}, got {metric!r}")


def sparsification_curve(uncertainty: np.ndarray, abs_err: np.ndarray, metric: str = "epe",
                         fractions: np.ndarray = FRACTIONS) -> np.ndarray:
    """Mean metric of the pixels left after removing the `f` most uncertain, for each f.

    uncertainty, abs_err: 1-D arrays over the valid pixels. Ties in the uncertainty are
    broken by pixel order (stable sort), so a constant map removes pixels in their order.
    """
    u = np.asarray(uncertainty, np.float64).reshape(-1)
    e = _per_pixel(metric, np.asarray(abs_err, np.float64).reshape(-1))
    if u.shape != e.shape:
        raise ValueError(f"uncertainty has {u.size} values, errors {e.size}")
    n = e.size
    if n == 0:
        return np.full(len(fractions), np.nan)
    order = np.argsort(-u, kind="stable")  # most uncertain first
    kept_sums = np.concatenate([[0.0], np.cumsum(e[order][::-1])])[::-1]  # sum of e[order][k:]
    out = []
    for f in fractions:
        k = min(int(np.floor(f * n)), n - 1)  # pixels removed; at least one stays
        out.append(kept_sums[k] / (n - k))
    return np.asarray(out)


def oracle_curve(abs_err: np.ndarray, metric: str = "epe",
                 fractions: np.ndarray = FRACTIONS) -> np.ndarray:
    """The sparsification curve of the true error as its own uncertainty (the lower bound)."""
    return sparsification_curve(abs_err, abs_err, metric, fractions)


def ause(uncertainty: np.ndarray, abs_err: np.ndarray, metric: str = "epe",
         fractions: np.ndarray = FRACTIONS) -> float:
    """Area between the sparsification curve and the oracle's (>= 0 up to ties)."""
    diff = (sparsification_curve(uncertainty, abs_err, metric, fractions)
            - oracle_curve(abs_err, metric, fractions))
    return float(np.trapezoid(diff, fractions))


def rank(x: np.ndarray) -> np.ndarray:
    """Ranks 1..n with ties given their average rank."""
    x = np.asarray(x, np.float64).reshape(-1)
    order = np.argsort(x, kind="stable")
    ranks = np.empty(x.size, np.float64)
    sx = x[order]
    starts = np.concatenate([[0], np.nonzero(np.diff(sx))[0] + 1])
    ends = np.concatenate([starts[1:], [x.size]])
    for s, e in zip(starts, ends):
        ranks[order[s:e]] = (s + e + 1) / 2.0  # mean of the ranks s+1 .. e
    return ranks


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman's rank correlation (Pearson's on average ranks); NaN when one is constant."""
    ra, rb = rank(a), rank(b)
    ra, rb = ra - ra.mean(), rb - rb.mean()
    den = np.sqrt((ra**2).sum() * (rb**2).sum())
    return float((ra * rb).sum() / den) if den > 0 else float("nan")


class UncertaintyAccumulator:
    """Per-image sparsification curves of several uncertainty maps, averaged over images.

    `update(maps, abs_err, valid)` with maps {name: [H, W]}; `summary()` gives, per map, the
    mean over images of AUSE (EPE and bad-3) and of Spearman's correlation with |error|,
    plus the image-averaged curves and the oracle's (for the plot).
    """

    def __init__(self, fractions: np.ndarray = FRACTIONS):
        self.fractions = fractions
        self.curves: dict = {}
        self.oracle = {m: [] for m in METRICS}
        self.rho: dict = {}

    def update(self, maps: Mapping[str, np.ndarray], abs_err: np.ndarray,
               valid: np.ndarray) -> None:
        v = np.asarray(valid, bool)
        if not v.any():
            return
        e = np.asarray(abs_err)[v]
        for m in METRICS:
            self.oracle[m].append(oracle_curve(e, m, self.fractions))
        for name, u in maps.items():
            uu = np.asarray(u)[v]
            c = self.curves.setdefault(name, {m: [] for m in METRICS})
            for m in METRICS:
                c[m].append(sparsification_curve(uu, e, m, self.fractions))
            self.rho.setdefault(name, []).append(spearman(uu, e))

    def summary(self) -> dict:
        out = {"fractions": self.fractions.tolist(), "num_images": len(self.oracle["epe"]),
               "oracle_curve": {m: np.mean(self.oracle[m], 0).tolist() for m in METRICS
                                if self.oracle[m]}, "maps": {}}
        for name, c in self.curves.items():
            row = {}
            for m in METRICS:
                per_image = [float(np.trapezoid(s - o, self.fractions))
                             for s, o in zip(c[m], self.oracle[m])]
                row[f"ause_{m}"] = float(np.mean(per_image))
                row[f"curve_{m}"] = np.mean(c[m], 0).tolist()
            rho = [r for r in self.rho[name] if np.isfinite(r)]  # NaN: a constant map
            row["spearman"] = float(np.mean(rho)) if rho else float("nan")
            out["maps"][name] = row
        return out


def format_table(name: str, summary: dict, samples: Optional[int] = None) -> str:
    """A markdown table of the summary (lower AUSE is better; higher Spearman is better)."""
    k = f", {samples} samples" if samples else ""
    lines = [f"### Uncertainty: {name} ({summary['num_images']} pairs{k})", "",
             "| uncertainty map | AUSE EPE (px) | AUSE bad-3 (%) | Spearman vs abs(error) |",
             "|---|---|---|---|"]
    for m, r in summary["maps"].items():
        lines.append(f"| {m} | {r['ause_epe']:.3f} | {100 * r['ause_bad_3px']:.2f} | "
                     f"{r['spearman']:.3f} |")
    lines.append("")
    lines.append("AUSE: area between the map's sparsification curve and the oracle's (lower is "
                 "better); per image, averaged over the pairs.")
    return "\n".join(lines) + "\n"


def plot_curves(summary: dict, path: str, title: str = "") -> None:
    """Sparsification curves (EPE and bad-3) of every map and the oracle, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    f = np.asarray(summary["fractions"])
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, m, unit in zip(axes, METRICS, ("EPE (px)", "bad-3 (%)")):
        scale = 100.0 if m == "bad_3px" else 1.0
        for name, r in summary["maps"].items():
            ax.plot(f * 100, np.asarray(r[f"curve_{m}"]) * scale,
                    label=f"{name} (AUSE {r[f'ause_{m}'] * scale:.3g})")
        if m in summary["oracle_curve"]:
            ax.plot(f * 100, np.asarray(summary["oracle_curve"][m]) * scale, "k--",
                    label="oracle")
        ax.set_xlabel("pixels removed, most uncertain first (%)")
        ax.set_ylabel(unit + " of the rest")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
