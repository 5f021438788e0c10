"""PNG figures of a ``cartpend evaluate`` campaign (matplotlib, Agg), from the runs.csv rows.

* ``success_vs_parameters.png``: success rate against each perturbed quantity (every plant parameter
  that was drawn, the delay, the force-limit scale, the push impulse), in equal-count bins, one line
  per controller, with the 95 % Wilson interval of each bin;
* ``swingup_time_hist.png``: histogram of the swing-up times per controller (runs that swung up);
* ``robustness.png``: success rate against the perturbation size: the campaign's ``levels`` when it
  has them (a sweep), else the binned size of the drawn plant error (largest |relative deviation|
  over the drawn parameters, divided by the campaign's range).
"""
from __future__ import annotations

import math
import pathlib

import numpy as np

from cartpend_control.metrics import wilson_interval


def _f(v):
    try:
        return float(v) if v != "" else math.nan
    except (TypeError, ValueError):
        return math.nan


def _rate(ok):
    n = len(ok)
    k = int(np.sum(ok))
    lo, hi = wilson_interval(k, n)
    return (k / n if n else math.nan), lo, hi


def _err(b):
    """Asymmetric error bars from (x, rate, low, high) rows (clipped at 0 against rounding)."""
    return np.clip([b[:, 1] - b[:, 2], b[:, 3] - b[:, 1]], 0.0, None)


def _binned(xs, ok, bins):
    """Equal-count bins of xs: centres, rates, lows, highs."""
    order = np.argsort(xs)
    out = []
    for part in np.array_split(order, bins):
        if part.size:
            r, lo, hi = _rate(ok[part])
            out.append((float(np.mean(xs[part])), r, lo, hi))
    return np.array(out).reshape(-1, 4)


def _per_controller(c, rows):
    for ctl in c["controllers"]:
        mine = [r for r in rows if r["controller"] == ctl["label"]]
        if mine:
            yield ctl["label"], mine


def _quantities(rows):
    """The perturbation columns that vary in this campaign: (column, label)."""
    cols = [k for k in rows[0] if k.startswith("rel_")] + ["delay_periods", "force_scale",
                                                            "push_impulse_Ns", "push_time_s"]
    out = []
    for k in cols:
        v = np.array([_f(r[k]) for r in rows])
        v = v[np.isfinite(v)]
        if v.size and np.ptp(v) > 0:
            label = f"{k[4:]} (relative error)" if k.startswith("rel_") else k
            out.append((k, label))
    return out


def write_figures(c: dict, rows: list[dict], out) -> list[pathlib.Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = pathlib.Path(out)
    paths = []
    if not rows:
        return paths
    bins = int(min(8, max(2, len(rows) // (20 * max(1, len(c["controllers"]))))))

    qs = _quantities(rows)
    if qs:
        ncol = 4
        nrow = math.ceil(len(qs) / ncol)
        fig, axes = plt.subplots(nrow, ncol, figsize=(4 * ncol, 2.8 * nrow), squeeze=False)
        for ax, (k, label) in zip(axes.flat, qs):
            for name, mine in _per_controller(c, rows):
                xs = np.array([_f(r[k]) for r in mine])
                ok = np.array([r["success"] == "1" for r in mine])
                keep = np.isfinite(xs)
                if k == "delay_periods":
                    vals = sorted(set(xs[keep]))
                    b = np.array([(v, *_rate(ok[keep][xs[keep] == v])) for v in vals])
                else:
                    b = _binned(xs[keep], ok[keep], bins)
                if b.size:
                    ax.errorbar(b[:, 0], b[:, 1], yerr=_err(b),
                                marker="o", capsize=2, label=name)
            ax.set_xlabel(label, fontsize=8)
            ax.set_ylim(-0.05, 1.05)
            ax.set_ylabel("success rate", fontsize=8)
            ax.grid(alpha=0.3)
        for ax in list(axes.flat)[len(qs):]:
            ax.axis("off")
        axes.flat[0].legend(fontsize=7)
        fig.suptitle(f"success against each perturbed quantity ({c['preset']}, {c['runs']} runs, "
                     f"seed {c['seed']}; bars: 95 % Wilson)")
        fig.tight_layout()
        p = out / "success_vs_parameters.png"
        fig.savefig(p, dpi=90)
        plt.close(fig)
        paths.append(p)

    fig, ax = plt.subplots(figsize=(7, 4))
    all_t = np.array([_f(r["swingup_time_s"]) for r in rows])
    fin = all_t[np.isfinite(all_t)]
    edges = np.linspace(fin.min(), fin.max() + 1e-9, 30) if fin.size else 10
    for name, mine in _per_controller(c, rows):
        t = np.array([_f(r["swingup_time_s"]) for r in mine])
        t = t[np.isfinite(t)]
        ax.hist(t, bins=edges, alpha=0.5, label=f"{name} ({t.size}/{len(mine)} swung up)")
    if c["success"]["within"] is not None:
        ax.axvline(c["success"]["within"], color="k", ls="--", lw=1, label="success deadline")
    ax.set_xlabel("swing-up time, s (upright within 0.05 rad held 2 s)")
    ax.set_ylabel("runs")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    p = out / "swingup_time_hist.png"
    fig.savefig(p, dpi=90)
    plt.close(fig)
    paths.append(p)

    fig, ax = plt.subplots(figsize=(7, 4))
    rel_cols = [k for k in rows[0] if k.startswith("rel_")]
    for name, mine in _per_controller(c, rows):
        ok = np.array([r["success"] == "1" for r in mine])
        if c.get("levels"):
            xs = np.array([_f(r["scale"]) for r in mine])
            b = np.array([(v, *_rate(ok[xs == v])) for v in sorted(set(xs))])
            xlabel = "perturbation level (x every range of the campaign)"
        else:
            rel = c["perturb"]["plant"]
            width = max(rel.values()) if isinstance(rel, dict) else rel
            dev = np.array([max([abs(_f(r[k])) for k in rel_cols] or [0.0]) for r in mine])
            xs = dev / width if width else dev
            b = _binned(xs, ok, bins)
            xlabel = "largest relative plant error / campaign range"
        if b.size:
            ax.errorbar(b[:, 0], b[:, 1], yerr=_err(b), marker="o",
                        capsize=3, label=name)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.05, 1.05)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("robustness (bars: 95 % Wilson)")
    fig.tight_layout()
    p = out / "robustness.png"
    fig.savefig(p, dpi=90)
    plt.close(fig)
    paths.append(p)
    return paths
