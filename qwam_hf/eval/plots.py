"""PNG plots of the analyses (matplotlib, imported lazily; ``pip install matplotlib``)."""
from __future__ import annotations

import os
from typing import Any, Mapping

__all__ = ["plot_block_latency", "plot_calibration", "plot_expert_mass", "plot_isotropy", "plot_mass_map",
           "plot_single_layer", "plot_spectra"]


def _plt():
    try:
        import matplotlib
    except ImportError as e:  # pragma: no cover
        raise ImportError("qwam_hf.eval.plots needs matplotlib: pip install matplotlib") from e
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: str | os.PathLike) -> str:
    path = os.fspath(path)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    if not getattr(fig, "_qwam_has_colorbar", False):
        fig.tight_layout(rect=(0, 0, 1, 0.94))
    fig.savefig(path, dpi=120, bbox_inches="tight")
    _plt().close(fig)
    return path


def _median(xs):
    xs = sorted(xs)
    n = len(xs)
    return 0.5 * (xs[(n - 1) // 2] + xs[n // 2]) if n else float("nan")


def plot_single_layer(studies: Mapping[str, Mapping[str, Any]], path: str | os.PathLike) -> str:
    """Fig. 3a: per model, action damage of a single W4A4 layer against its local error and its AOG score,
    each score divided by its median over the layers (log-log), Pearson ρ in the legend."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(studies), figsize=(4.2 * len(studies), 3.6), squeeze=False)
    for ax, (fam, st) in zip(axes[0], studies.items()):
        rows = st["layers"]
        dmg = [r["damage"] for r in rows]
        for key, color, label in (("local", "tab:gray", "local error ‖δ‖²"), ("aog", "tab:red", "AOG E[δᵀG̃δ]")):
            sc = [r[key] for r in rows]
            med = _median([v for v in sc if v > 0]) or 1.0
            rho = st[f"pearson_{key}"]
            ax.scatter([v / med for v in sc], dmg, s=12, alpha=0.75, color=color, label=f"{label}: ρ={rho:.2f}")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("criterion / median over layers")
        ax.set_ylabel("action NRMSE (one layer W4A4)")
        ax.set_title(fam)
        ax.legend(fontsize=7, loc="upper left")
    fig.suptitle("Fig. 3a: which criterion predicts the action damage of a layer")
    return _save(fig, path)


def plot_spectra(spectra: Mapping[str, Mapping[str, Mapping[str, Any]]], path: str | os.PathLike) -> str:
    """Fig. 3b: the leading eigenvalues of the rotated AOG (normalised by λ₁), rank r dashed."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(spectra), figsize=(4.2 * len(spectra), 3.4), squeeze=False)
    for ax, (fam, per) in zip(axes[0], spectra.items()):
        ranks = set()
        for name, sp in per.items():
            ys = [max(v, 1e-16) for v in sp["normalized"]]
            ax.semilogy(range(1, len(ys) + 1), ys, lw=1.2, label=f"{name} (d={sp['d']})")
            ranks.add(sp["rank"])
        for r in sorted(ranks):
            ax.axvline(r, ls="--", color="k", lw=0.8)
        ax.set_xlabel("eigenvalue index j")
        ax.set_ylabel("λ_j / λ_1")
        ax.set_title(fam)
        ax.legend(fontsize=6)
    fig.suptitle("Fig. 3b: spectrum of the rotated AOG (dashed: rank kept)")
    return _save(fig, path)


def plot_expert_mass(masses: Mapping[str, Mapping[str, Mapping[str, float]]], path: str | os.PathLike) -> str:
    """Fig. 3c: per model and expert, share of the action mass against share of the parameters."""
    plt = _plt()
    labels, mass, params = [], [], []
    for fam, per in masses.items():
        for e, v in per.items():
            labels.append(f"{fam}\n{e}")
            mass.append(100 * v["mass_share"])
            params.append(100 * v["param_share"])
    fig, ax = plt.subplots(figsize=(max(5.0, 1.1 * len(labels)), 3.4))
    xs = range(len(labels))
    ax.bar([x - 0.2 for x in xs], mass, width=0.4, label="action mass μ_E (Eq. 10)", color="tab:red")
    ax.bar([x + 0.2 for x in xs], params, width=0.4, label="parameters", color="tab:blue")
    ax.set_xticks(list(xs))
    ax.set_xticklabels(labels, fontsize=7)
    ax.set_ylabel("share (%)")
    ax.legend(fontsize=7)
    ax.set_title("Fig. 3c: action mass vs parameter share per expert")
    return _save(fig, path)


def plot_mass_map(mass_map: Mapping[str, Any], path: str | os.PathLike, title: str = "") -> str:
    """Fig. 8: ``tr G̃_ℓ`` share per layer (rows: layer types, columns: blocks), one log colour scale for all
    experts; zero-mass cells grey."""
    plt = _plt()
    import matplotlib.colors as mcolors

    experts = mass_map["experts"]
    vals = [v for e in experts.values() for row in e["grid"].values() for v in row.values() if v > 0]
    vmin, vmax = (min(vals), max(vals)) if vals else (1e-6, 1.0)
    fig, axes = plt.subplots(len(experts), 1, figsize=(7, 1.0 + 0.32 * sum(len(e["grid"]) for e in experts.values())
                                                        + 0.6 * len(experts)), squeeze=False)
    im = None
    for ax, (e, info) in zip(axes[:, 0], experts.items()):
        types = list(info["grid"])
        blocks = sorted({b for row in info["grid"].values() for b in row})
        grid = [[info["grid"][t].get(b, float("nan")) for b in blocks] for t in types]
        masked = [[(v if (v == v and v > 0) else float("nan")) for v in row] for row in grid]
        ax.set_facecolor("0.8")
        im = ax.imshow(masked, aspect="auto", cmap="viridis", norm=mcolors.LogNorm(vmin=vmin, vmax=vmax))
        ax.set_yticks(range(len(types)))
        ax.set_yticklabels([f"{t}  ({100 * info['type_share'][t]:.1f}%)" for t in types], fontsize=6)
        ax.set_xticks(range(len(blocks)))
        ax.set_xticklabels(blocks, fontsize=6)
        ax.set_title(f"{e}: {100 * info['mass_share']:.1f}% of the action mass", fontsize=8)
    if im is not None:
        fig._qwam_has_colorbar = True
        fig.colorbar(im, ax=axes[:, 0].tolist(), label="share of tr G̃ (log)")
    fig.suptitle(title or "Fig. 8: action mass per layer")
    return _save(fig, path)


def plot_isotropy(checks: Mapping[str, Mapping[str, Any]], path: str | os.PathLike) -> str:
    """App. A.5: median shares of the residual norm and of the damage inside span(V) vs a random subspace,
    and the dynamic-range shrink from deflation, per model."""
    plt = _plt()
    fams = list(checks)
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.2))
    x = range(len(fams))
    med = [checks[f]["median"] for f in fams]
    axes[0].bar([i - 0.25 for i in x], [100 * m["norm_share_V"] for m in med], 0.25, label="span(V)")
    axes[0].bar(list(x), [100 * m["norm_share_R"] for m in med], 0.25, label="random")
    axes[0].bar([i + 0.25 for i in x], [100 * m["r_over_d"] for m in med], 0.25, label="r/d")
    axes[0].set_title("share of ‖δ‖² (%)")
    axes[1].bar([i - 0.2 for i in x], [100 * m["damage_share_V"] for m in med], 0.4, label="span(V)")
    axes[1].bar([i + 0.2 for i in x], [100 * m["damage_share_R"] for m in med], 0.4, label="random")
    axes[1].set_title("share of the damage δᵀG̃δ (%)")
    axes[2].bar([i - 0.2 for i in x], [m["range_shrink_V"] for m in med], 0.4, label="deflate V")
    axes[2].bar([i + 0.2 for i in x], [m["range_shrink_R"] for m in med], 0.4, label="deflate random")
    axes[2].set_ylim(0.5, 1.05)
    axes[2].set_title("group range after / before deflation")
    for ax in axes:
        ax.set_xticks(list(x))
        ax.set_xticklabels(fams)
        ax.legend(fontsize=7)
    fig.suptitle("App. A.5: is the rotated 4-bit residual isotropic? (medians over layers)")
    return _save(fig, path)


def plot_calibration(overlaps: Mapping[str, Any], path: str | os.PathLike) -> str:
    """App. C.3: subspace overlap between calibration sets vs random, and NRMSE per calibration seed."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(8, 3.0))
    pairs = overlaps["pairs"]
    axes[0].bar(range(len(pairs)), [100 * p["mean_overlap"] for p in pairs], color="tab:red", label="seed pairs")
    axes[0].axhline(100 * overlaps["random_overlap"], ls="--", color="k", label="random subspace")
    axes[0].set_xticks(range(len(pairs)))
    axes[0].set_xticklabels([f"{p['seeds'][0]}-{p['seeds'][1]}" if "seeds" in p else f"{p['i']}-{p['j']}"
                             for p in pairs], fontsize=7)
    axes[0].set_ylabel("‖V₁ᵀV₂‖²_F / r (%)")
    axes[0].legend(fontsize=7)
    nr = overlaps.get("nrmse_per_seed", {})
    axes[1].bar([str(k) for k in nr], list(nr.values()), color="tab:blue")
    axes[1].set_ylabel("Q-WAM action NRMSE")
    axes[1].set_xlabel("calibration seed")
    fig.suptitle("App. C.3: sensitivity to the calibration set")
    return _save(fig, path)


def plot_block_latency(blocks: Mapping[str, Mapping[str, Any]], path: str | os.PathLike, card: str = "") -> str:
    """Fig. 5: per ``full`` preset, the speedup over bf16 of one action chunk's quantized layers
    (``benchmarks/kernels_bench.py``'s ``fig5`` results: ``bf16_ms`` / ``qwam_ms`` all quantized, ``bf16_ms`` /
    ``planner_ms`` as the planner mixes them) beside the paper's L40S speedup (``paper_speedup_l40s``); each bar is
    labelled with its value and the chunk's milliseconds."""
    plt = _plt()
    fams = list(blocks)
    fig, ax = plt.subplots(figsize=(2.4 + 2.2 * len(fams), 3.8))
    bars = (("qwam_ms", "W4A4 + ASP, every layer", "tab:red"),
            ("planner_ms", "planner mix (slower layers kept in bf16)", "tab:blue"),
            (None, "paper, L40S", "lightgray"))
    width = 0.8 / len(bars)
    for j, (key, label, color) in enumerate(bars):
        xs = [i + (j - 1) * width for i in range(len(fams))]
        if key is None:
            ys = [float(blocks[f].get("paper_speedup_l40s") or 0.0) for f in fams]
            notes = ["" for _ in fams]
        else:
            ys = [float(blocks[f]["bf16_ms"]) / float(blocks[f][key]) for f in fams]
            notes = [f"\n{float(blocks[f][key]):.1f} ms" for f in fams]
        ax.bar(xs, ys, width, color=color, label=label)
        for x, y, note in zip(xs, ys, notes):
            ax.text(x, y, f"{y:.2f}x{note}", ha="center", va="bottom", fontsize=7)
    ax.axhline(1.0, color="black", lw=0.8, ls="--")
    ax.set_xticks(range(len(fams)))
    ax.set_xticklabels([f"{f} (T={blocks[f].get('steps', '?')})\nbf16 {float(blocks[f]['bf16_ms']):.1f} ms" for f in fams],
                       fontsize=8)
    ax.set_ylabel("speedup over bf16 (one action chunk)")
    top = max([1.0] + [float(b.get("paper_speedup_l40s") or 0) for b in blocks.values()]
              + [float(b["bf16_ms"]) / float(b[k]) for b in blocks.values() for k in ("qwam_ms", "planner_ms")])
    ax.set_ylim(0, top * 1.3)
    ax.legend(fontsize=7, loc="upper left")
    fig.suptitle(f"Fig. 5: quantized action-path layers vs bf16{' on ' + card if card else ''}")
    return _save(fig, path)
