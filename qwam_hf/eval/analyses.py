"""The paper's analyses, reproduced on a model: Fig. 3a/b/c, Fig. 8, App. A.5 and App. C.3.

* :func:`single_layer_study` (Fig. 3a): quantize one layer at a time to W4A4 and compare the action damage
  with the AOG prediction ``E[δᵀG̃δ]`` (Eq. 5) and the local error ``E‖δ‖²``.
* :func:`rotation_choice_study` (beyond the paper): the same per-layer damage with and without the block
  Hadamard rotation (Eq. 3), paired per layer.
* :func:`aog_spectra` (Fig. 3b): the leading eigenvalues of the rotated AOG ``G̃`` (Eq. 7).
* :func:`expert_mass` / :func:`layer_mass_map` (Fig. 3c, Fig. 8): action mass ``μ_E`` (Eq. 10) per expert
  against its parameter share, and ``tr G̃_ℓ`` per layer arranged by layer type and block.
* :func:`isotropy_check` (App. A.5): the share of the 4-bit residual inside ``span(V)``, the share of the
  damage it carries, and the shrink of the dynamic range from deflation (Eq. 8).
* :func:`subspace_overlap` (App. C.3): ``‖V₁ᵀV₂‖²_F / r`` between calibration sets.
* :func:`error_decomposition` (beyond the paper): each method's action error with only the activations, only
  the weights, or both rounded to 4 bits.
"""
from __future__ import annotations

import math
import re
from typing import Any, Iterable, Sequence

import torch
from torch import Tensor, nn

from qwam_hf import ops

__all__ = [
    "SimulatedLinear", "aog_spectra", "capture_inputs", "error_decomposition", "expert_mass", "isotropy_check", "layer_mass_map", "layer_transforms",
    "pearson", "random_subspace_overlap", "rotated_residual", "rotation_choice_study", "single_layer_study", "spearman",
    "subspace_overlap", "top_subspace",
]


# ---------------------------------------------------------------------------------------------- statistics helpers
def pearson(x: Sequence[float], y: Sequence[float]) -> float:
    """Pearson correlation coefficient (NaN when a series is constant or has < 2 points)."""
    a, b = torch.tensor(list(x), dtype=torch.float64), torch.tensor(list(y), dtype=torch.float64)
    if a.numel() < 2 or a.numel() != b.numel():
        return float("nan")
    a, b = a - a.mean(), b - b.mean()
    den = float(a.norm() * b.norm())
    return float((a * b).sum()) / den if den > 0 else float("nan")


def _ranks(x: Tensor) -> Tensor:
    order = torch.argsort(x, stable=True)
    r = torch.empty_like(x)
    r[order] = torch.arange(x.numel(), dtype=x.dtype)
    # average ties
    for v in torch.unique(x):
        m = x == v
        if int(m.sum()) > 1:
            r[m] = r[m].mean()
    return r


def spearman(x: Sequence[float], y: Sequence[float]) -> float:
    """Spearman rank correlation (Pearson of the ranks, ties averaged)."""
    a, b = torch.tensor(list(x), dtype=torch.float64), torch.tensor(list(y), dtype=torch.float64)
    if a.numel() < 2 or a.numel() != b.numel():
        return float("nan")
    return pearson(_ranks(a).tolist(), _ranks(b).tolist())


# ---------------------------------------------------------------------------------------------- activations
@torch.no_grad()
def capture_inputs(model: nn.Module, samples: Sequence[dict], noises: Sequence[Tensor], names: Iterable[str], *,
                   adapter: Any = None, num_inference_steps: int | None = None, max_rows: int | None = 4096,
                   seed: int = 0) -> dict[str, Tensor]:
    """The inputs of layers ``names`` at every call (conditioning pass and every Euler step), as ``(M, K)``
    float32 rows — the token–step pairs ``i`` of Eq. 5. At most ``max_rows`` rows per layer are kept
    (a seeded uniform subsample)."""
    from qwam_hf.eval.fidelity import generate_chunks

    names = list(names)
    store: dict[str, list[Tensor]] = {n: [] for n in names}
    hooks = []
    for n in names:
        mod = model.get_submodule(n)

        def hook(module, args, _n=n):
            x = args[0]
            store[_n].append(x.detach().reshape(-1, x.shape[-1]).float().cpu())

        hooks.append(mod.register_forward_pre_hook(hook))
    try:
        generate_chunks(model, samples, noises, adapter=adapter, num_inference_steps=num_inference_steps)
    finally:
        for h in hooks:
            h.remove()
    g = torch.Generator().manual_seed(int(seed))
    out = {}
    for n, rows in store.items():
        if not rows:
            raise ValueError(f"layer {n!r} was never called while generating actions; is it a target of this model?")
        x = torch.cat(rows)
        if max_rows is not None and x.shape[0] > max_rows:
            x = x[torch.randperm(x.shape[0], generator=g)[:max_rows]]
        out[n] = x
    return out


def layer_transforms(name: str, linear: nn.Linear, stats: Any, config: Any) -> tuple[Tensor, int]:
    """Q-WAM's smoothing ``s`` (App. B.1) and Hadamard block (Eq. 3) of a layer."""
    s = ops.smooth_factors(stats.act_absmax(name).to(linear.weight.device), linear.weight, float(config.alpha))
    from qwam_hf.plan.qwam import hadamard_cap_for

    return s, ops.hadamard_block_size(linear.in_features, hadamard_cap_for(config, name))


def rotated_residual(x: Tensor, smooth: Tensor | None, block: int, basis: Tensor | None = None,
                     group_size: int = 32) -> tuple[Tensor, Tensor]:
    """``(x̃, δ)`` in float64: ``x̃ = H diag(s)⁻¹x`` (Eq. 3), optionally deflated by ``V`` (Eq. 8), and the
    Eq. 2 residual ``δ = Q4(x̃) − x̃`` (per token, groups of 32)."""
    xt = ops.transform_activation(x.double(), None if smooth is None else smooth.double(), block)
    if basis is not None:
        _, xt = ops.asp_project(xt, basis.double())
    codes, scales = ops.quantize_groupwise(xt, group_size=group_size)
    return xt, ops.dequantize_groupwise(codes, scales, group_size) - xt


def top_subspace(stats: Any, name: str, smooth: Tensor | None, block: int, rank: int) -> tuple[Tensor, Tensor]:
    """``(λ descending, V = top-r eigenvectors)`` of ``G̃ = H diag(s) G diag(s) H`` (Eq. 7), float64."""
    evals, evecs = stats.eigen(name, None if smooth is None else smooth.cpu(), block)
    return evals, evecs[:, :rank]


# ---------------------------------------------------------------------------------------------- Fig. 3a
@torch.no_grad()
def single_layer_study(model: nn.Module, samples: Sequence[dict], stats: Any, config: Any = None, *,
                       names: Sequence[str] | None = None, adapter: Any = None, seed: int = 0,
                       num_inference_steps: int | None = None, max_rows: int | None = 4096,
                       activation_only: bool = True) -> dict[str, Any]:
    """Fig. 3a: for each layer alone quantized to W4A4 (smoothing + rotation, no branch), the action damage
    against two per-layer criteria.

    * ``damage``: action NRMSE (:func:`qwam_hf.eval.fidelity.nrmse`) of the model with only that layer
      quantized, same conditioning and initial noise as the float model;
    * ``aog``: the AOG prediction ``E_i[δ_iᵀ G̃ δ_i]`` (Eq. 5) of the expected squared action change per
      input, with ``δ_i`` the Eq. 2 residual of the layer's rotated input at token–step pair ``i``;
      ``aog_nrmse = sqrt(aog / E_n‖a_n‖²)`` puts it on the damage's scale;
    * ``local``: the local error ``E_i‖δ_i‖²`` that round-to-nearest minimises;
    * ``damage_a4`` (with ``activation_only``): the NRMSE when only that layer's *input* is quantized (weights
      float) — exactly the perturbation Eq. 5 models, so ``aog_nrmse`` should match it to first order.

    Returns ``{"layers": [row per layer], "pearson_aog", "pearson_local", "spearman_aog", "spearman_local",
    "pearson_aog_sq"}`` (``_sq``: against the squared damage, the quantity Eq. 5 is linear in).
    """
    from qwam_hf.eval.fidelity import generate_chunks, initial_noises, nrmse
    from qwam_hf.hf.config import QWAMConfig
    from qwam_hf.layer import QWAMLinear
    from qwam_hf.wams.adapter import get_adapter

    config = config or QWAMConfig()
    adapter = get_adapter(model, adapter)
    names = list(names) if names is not None else list(adapter.resolve(model))
    noises = initial_noises(model, samples, seed, adapter)
    ref = generate_chunks(model, samples, noises, adapter=adapter, num_inference_steps=num_inference_steps)
    rows_n = sum(a.shape[0] for a in ref)
    mean_sq = sum(float(a.double().square().sum()) for a in ref) / rows_n
    inputs = capture_inputs(model, samples, noises, names, adapter=adapter,
                            num_inference_steps=num_inference_steps, max_rows=max_rows, seed=seed)
    expert_of = _expert_fn(adapter)
    layers = []
    for n in names:
        lin = model.get_submodule(n)
        s, block = layer_transforms(n, lin, stats, config)
        _, delta = rotated_residual(inputs[n], s, block)
        g = stats.rotated_gramian(n, s.cpu(), block)
        aog = float(((delta @ g) * delta).sum(-1).mean())
        local = float(delta.square().sum(-1).mean())
        q = QWAMLinear.from_linear(lin, smooth=s, rotate=True, config=config, name=n)
        parent_name, _, child = n.rpartition(".")
        parent = model.get_submodule(parent_name) if parent_name else model
        setattr(parent, child, q)
        try:
            act = generate_chunks(model, samples, noises, adapter=adapter, num_inference_steps=num_inference_steps)
        finally:
            setattr(parent, child, lin)
        row = {"name": n, "expert": expert_of(n), "damage": nrmse(act, ref), "aog": aog,
               "aog_nrmse": math.sqrt(max(aog, 0.0) / mean_sq), "local": local, "trace": stats.trace(n, s.cpu())}
        if activation_only:
            handle = lin.register_forward_pre_hook(_fake_quant_input(s, block, int(config.group_size)))
            try:
                act = generate_chunks(model, samples, noises, adapter=adapter, num_inference_steps=num_inference_steps)
            finally:
                handle.remove()
            row["damage_a4"] = nrmse(act, ref)
        layers.append(row)
    dmg = [r["damage"] for r in layers]
    return {
        "layers": layers,
        "pearson_aog": pearson(dmg, [r["aog"] for r in layers]),
        "pearson_local": pearson(dmg, [r["local"] for r in layers]),
        "pearson_aog_sq": pearson([d * d for d in dmg], [r["aog"] for r in layers]),
        "pearson_aog_nrmse": pearson(dmg, [r["aog_nrmse"] for r in layers]),
        "spearman_aog": spearman(dmg, [r["aog"] for r in layers]),
        "spearman_local": spearman(dmg, [r["local"] for r in layers]),
        **({"pearson_a4_vs_aog_nrmse": pearson([r["damage_a4"] for r in layers], [r["aog_nrmse"] for r in layers]),
            "median_ratio_aog_nrmse_to_a4": float(torch.tensor(
                [r["aog_nrmse"] / r["damage_a4"] for r in layers if r["damage_a4"] > 0], dtype=torch.float64
            ).median()) if any(r["damage_a4"] > 0 for r in layers) else float("nan")} if activation_only else {}),
    }


def rotation_choice_study(model: nn.Module, samples: Sequence[dict], stats: Any, config: Any = None, *,
                          names: Sequence[str] | None = None, adapter: Any = None, seed: int = 0,
                          num_inference_steps: int | None = None, max_rows: int | None = 4096) -> dict[str, Any]:
    """Per layer, does the block Hadamard rotation (Eq. 3) help or hurt? Each layer alone is quantized to W4A4
    with smoothing (App. B.1), once with the rotation (``config.hadamard_cap``) and once without (cap 1), as in
    :func:`single_layer_study`; the two action damages (NRMSE against the float model, same conditioning and
    noise) and AOG predictions ``E[δᵀG̃δ]`` (Eq. 5/7) are paired.

    Returns ``{"layers": [{name, expert, block, damage_rotate, damage_smooth, aog_rotate, aog_smooth,
    rotation_hurts}], "experts": {expert: {layers, rotation_hurts, median_damage_ratio}}, "rotation_hurts",
    "layers_compared"}``; ``median_damage_ratio`` is the median of ``damage_rotate / damage_smooth``, and layers
    whose width leaves no rotation (block 1) are not compared.
    """
    import copy as _copy

    from qwam_hf.hf.config import QWAMConfig
    from qwam_hf.plan.qwam import hadamard_cap_for
    from qwam_hf.wams.adapter import get_adapter

    config = config or QWAMConfig()
    if int(config.hadamard_cap) <= 1:
        raise ValueError("rotation_choice_study compares the rotation against none: config.hadamard_cap must be > 1")
    adapter = get_adapter(model, adapter)
    names = list(names) if names is not None else list(adapter.resolve(model))
    flat = _copy.deepcopy(config)
    flat.hadamard_cap = 1
    flat.hadamard_cap_per_layer = {}
    kw = dict(names=names, adapter=adapter, seed=seed, num_inference_steps=num_inference_steps, max_rows=max_rows,
              activation_only=False)
    rot = {r["name"]: r for r in single_layer_study(model, samples, stats, config, **kw)["layers"]}
    smo = {r["name"]: r for r in single_layer_study(model, samples, stats, flat, **kw)["layers"]}
    layers = []
    for n in names:
        block = ops.hadamard_block_size(model.get_submodule(n).in_features, hadamard_cap_for(config, n))
        a, b = rot[n], smo[n]
        layers.append({"name": n, "expert": a["expert"], "block": block, "damage_rotate": a["damage"],
                       "damage_smooth": b["damage"], "aog_rotate": a["aog"], "aog_smooth": b["aog"],
                       "rotation_hurts": bool(block > 1 and a["damage"] > b["damage"])})
    compared = [r for r in layers if r["block"] > 1]
    experts: dict[str, dict[str, Any]] = {}
    for e in dict.fromkeys(str(r["expert"]) for r in compared):
        rows = [r for r in compared if str(r["expert"]) == e]
        ratios = torch.tensor([r["damage_rotate"] / r["damage_smooth"] for r in rows if r["damage_smooth"] > 0],
                              dtype=torch.float64)
        experts[e] = {"layers": len(rows), "rotation_hurts": sum(r["rotation_hurts"] for r in rows),
                      "median_damage_ratio": float(ratios.median()) if ratios.numel() else float("nan")}
    return {"layers": layers, "experts": experts, "layers_compared": len(compared),
            "rotation_hurts": sum(r["rotation_hurts"] for r in compared)}


def _fake_quant_input(smooth: Tensor, block: int, group_size: int):
    """A forward pre-hook replacing a layer's input ``x`` by ``diag(s)H·Q4(H diag(s)⁻¹x)`` (Eq. 2-3, weights float)."""
    def hook(module, args):
        x = args[0]
        xt = ops.transform_activation(x, smooth, block)
        codes, scales = ops.quantize_groupwise(xt, group_size=group_size)
        xq = ops.block_hadamard(ops.dequantize_groupwise(codes, scales, group_size), block) * smooth
        return (xq.to(x.dtype), *args[1:])

    return hook


def _expert_fn(adapter: Any):
    def of(n: str) -> str | None:
        try:
            return adapter.expert_of(n)
        except (ValueError, AttributeError):
            return None

    return of


# ---------------------------------------------------------------------------------------------- Fig. 3b
def aog_spectra(model: nn.Module, stats: Any, names: Sequence[str], config: Any = None, k: int = 128
                ) -> dict[str, dict[str, Any]]:
    """Fig. 3b: the first ``k`` eigenvalues of ``G̃`` per layer (descending, and normalised by ``λ₁``), the
    rank ``r`` kept, and the share of ``tr G̃`` in the top ``r`` (Prop. 1: the damage a rank-r branch removes)."""
    from qwam_hf.hf.config import QWAMConfig

    config = config or QWAMConfig()
    out = {}
    for n in names:
        lin = model.get_submodule(n)
        s, block = layer_transforms(n, lin, stats, config)
        evals, _ = stats.eigen(n, s.cpu(), block)
        r = int(config.rank_for(n))
        tot = float(evals.sum())
        out[n] = {"eigenvalues": evals[:k].tolist(),
                  "normalized": (evals[:k] / evals[0]).tolist() if float(evals[0]) > 0 else [0.0] * min(k, len(evals)),
                  "rank": r, "d": lin.in_features,
                  "captured": float(evals[:r].sum()) / tot if tot > 0 else 0.0}
    return out


# ---------------------------------------------------------------------------------------------- Fig. 3c / Fig. 8
def expert_mass(model: nn.Module, stats: Any, config: Any = None, adapter: Any = None) -> dict[str, dict[str, float]]:
    """Fig. 3c: per expert, its share of the action mass ``μ_E = Σ tr G̃_ℓ`` (Eq. 10, Q-WAM's smoothing) and
    its share of the target weights."""
    from qwam_hf.hf.config import QWAMConfig
    from qwam_hf.wams.adapter import get_adapter

    config = config or QWAMConfig()
    adapter = get_adapter(model, adapter)
    parts = adapter.partition(model)
    mass, params = {}, {}
    for e, names in parts.items():
        mass[e] = sum(stats.trace(n, layer_transforms(n, model.get_submodule(n), stats, config)[0].cpu())
                      for n in names)
        params[e] = sum(model.get_submodule(n).weight.numel() for n in names)
    mt, pt = sum(mass.values()), sum(params.values())
    return {e: {"mass": mass[e], "mass_share": mass[e] / mt if mt > 0 else 0.0, "params": params[e],
                "param_share": params[e] / pt} for e in parts}


_BLOCK_RE = re.compile(r"^(?P<prefix>.*?)(?P<kind>[A-Za-z_]*blocks)\.(?P<idx>\d+)\.(?P<type>.+)$")


def layer_mass_map(model: nn.Module, stats: Any, config: Any = None, adapter: Any = None) -> dict[str, Any]:
    """Fig. 8: ``tr G̃_ℓ`` of every target as a share of the model's total, arranged per expert as
    ``{layer type: {block index: share}}``, plus each layer type's share of its own expert's mass and the
    layers with exactly zero mass."""
    from qwam_hf.hf.config import QWAMConfig
    from qwam_hf.wams.adapter import get_adapter

    config = config or QWAMConfig()
    adapter = get_adapter(model, adapter)
    parts = adapter.partition(model)
    mass = {n: stats.trace(n, layer_transforms(n, model.get_submodule(n), stats, config)[0].cpu())
            for names in parts.values() for n in names}
    total = sum(mass.values())
    experts = {}
    for e, names in parts.items():
        grid: dict[str, dict[int, float]] = {}
        emass = sum(mass[n] for n in names)
        for n in names:
            m = _BLOCK_RE.match(n)
            kind, idx = ((m.group("kind") + ":" + m.group("type")), int(m.group("idx"))) if m else (n, 0)
            grid.setdefault(kind, {})[idx] = mass[n] / total if total > 0 else 0.0
        type_share = {t: (sum(v.values()) * total / emass if emass > 0 else 0.0) for t, v in grid.items()}
        experts[e] = {"grid": grid, "type_share": type_share, "mass_share": emass / total if total > 0 else 0.0}
    return {"experts": experts, "zero_mass_layers": [n for n, v in mass.items() if v == 0.0],
            "orders_of_magnitude": (math.log10(max(mass.values()) / min(v for v in mass.values() if v > 0))
                                    if any(v > 0 for v in mass.values()) else 0.0)}


# ---------------------------------------------------------------------------------------------- App. A.5
def _random_basis(d: int, r: int, seed: int) -> Tensor:
    g = torch.Generator().manual_seed(int(seed))
    q, _ = torch.linalg.qr(torch.randn(d, r, generator=g, dtype=torch.float64))
    return q


def _group_absmax(x: Tensor, group_size: int = 32) -> Tensor:
    return x.reshape(*x.shape[:-1], -1, group_size).abs().amax(-1)


@torch.no_grad()
def isotropy_check(model: nn.Module, samples: Sequence[dict], stats: Any, names: Sequence[str], config: Any = None,
                   *, adapter: Any = None, seed: int = 0, num_inference_steps: int | None = None,
                   max_rows: int | None = 4096) -> dict[str, Any]:
    """App. A.5 "Checking the isotropic noise model", per layer and as medians over ``names``.

    With ``δ`` the Eq. 2 residual of the rotated input ``x̃`` (no branch), ``V`` the top-``r`` eigenvectors of
    ``G̃`` and ``R`` a random orthonormal ``d × r`` basis:

    * ``norm_share_V = E‖Vᵀδ‖² / E‖δ‖²`` (isotropy predicts ``r/d``), and the same for ``R``;
    * ``damage_share_V = E[(VVᵀδ)ᵀG̃(VVᵀδ)] / E[δᵀG̃δ]`` — the share of the action damage that the component
      inside ``span(V)`` carries — and the same for ``R``;
    * ``range_shrink_V``: median over tokens and groups of ``absmax_g(x̃⊥) / absmax_g(x̃)`` with
      ``x̃⊥ = (I − VVᵀ)x̃`` (Eq. 8): how much deflation shrinks the range that sets the scale ``ς`` of Eq. 2.
    """
    from qwam_hf.eval.fidelity import initial_noises
    from qwam_hf.hf.config import QWAMConfig
    from qwam_hf.wams.adapter import get_adapter

    config = config or QWAMConfig()
    adapter = get_adapter(model, adapter)
    noises = initial_noises(model, samples, seed, adapter)
    inputs = capture_inputs(model, samples, noises, names, adapter=adapter,
                            num_inference_steps=num_inference_steps, max_rows=max_rows, seed=seed)
    layers = []
    for i, n in enumerate(names):
        lin = model.get_submodule(n)
        s, block = layer_transforms(n, lin, stats, config)
        r = int(config.rank_for(n))
        d = lin.in_features
        _, v = top_subspace(stats, n, s, block, r)
        rnd = _random_basis(d, r, seed + 1 + i)
        g = stats.rotated_gramian(n, s.cpu(), block)
        xt, delta = rotated_residual(inputs[n], s, block)
        total_norm = float(delta.square().sum())
        total_dmg = float(((delta @ g) * delta).sum())
        row = {"name": n, "d": d, "rank": r, "r_over_d": r / d}
        for tag, basis in (("V", v), ("R", rnd)):
            proj = (delta @ basis) @ basis.T
            row[f"norm_share_{tag}"] = float(proj.square().sum()) / total_norm if total_norm > 0 else float("nan")
            row[f"damage_share_{tag}"] = (float(((proj @ g) * proj).sum()) / total_dmg if total_dmg > 0
                                          else float("nan"))
            _, x_perp = ops.asp_project(xt, basis)
            full, defl = _group_absmax(xt), _group_absmax(x_perp)
            ok = full > 0
            row[f"range_shrink_{tag}"] = float((defl[ok] / full[ok]).median()) if bool(ok.any()) else float("nan")
        layers.append(row)
    keys = [k for k in layers[0] if k not in ("name",)] if layers else []
    med = {k: float(torch.tensor([float(r[k]) for r in layers], dtype=torch.float64).median()) for k in keys}
    return {"layers": layers, "median": med}


# ---------------------------------------------------------------------------------------------- App. C.3
def subspace_overlap(v1: Tensor, v2: Tensor) -> float:
    """``‖V₁ᵀV₂‖²_F / r`` for two ``d × r`` orthonormal bases (1 = same subspace; ``r/d`` expected at random)."""
    if v1.shape != v2.shape or v1.ndim != 2:
        raise ValueError(f"subspace_overlap needs two bases of the same shape (d, r), got {tuple(v1.shape)} and "
                         f"{tuple(v2.shape)}")
    return float((v1.double().T @ v2.double()).square().sum()) / v1.shape[1]


def random_subspace_overlap(d: int, r: int, seed: int = 0, trials: int = 8) -> float:
    """Mean ``‖V₁ᵀR‖²_F / r`` of a fixed and random rank-``r`` subspaces in ``ℝ^d`` (→ ``r/d``)."""
    v = _random_basis(d, r, seed)
    return sum(subspace_overlap(v, _random_basis(d, r, seed + 1 + t)) for t in range(trials)) / trials


def calibration_overlap(model: nn.Module, stats_list: Sequence[Any], names: Sequence[str], config: Any = None,
                        seed: int = 0) -> dict[str, Any]:
    """App. C.3: protected-subspace overlap between every pair of calibration sets, averaged over layers
    (each set recomputes its own smoothing, rotation is fixed), against a random subspace of the same rank."""
    from qwam_hf.hf.config import QWAMConfig

    config = config or QWAMConfig()
    bases = []
    for st in stats_list:
        per = {}
        for n in names:
            lin = model.get_submodule(n)
            s, block = layer_transforms(n, lin, st, config)
            per[n] = top_subspace(st, n, s, block, int(config.rank_for(n)))[1]
        bases.append(per)
    pairs = []
    for i in range(len(bases)):
        for j in range(i + 1, len(bases)):
            vals = [subspace_overlap(bases[i][n], bases[j][n]) for n in names]
            pairs.append({"i": i, "j": j, "mean_overlap": sum(vals) / len(vals)})
    rnd = [random_subspace_overlap(model.get_submodule(n).in_features, int(config.rank_for(n)), seed + k)
           for k, n in enumerate(names)]
    return {"pairs": pairs, "mean_overlap": (sum(p["mean_overlap"] for p in pairs) / len(pairs)) if pairs else
            float("nan"), "random_overlap": sum(rnd) / len(rnd),
            "chance_r_over_d": sum(int(config.rank_for(n)) / model.get_submodule(n).in_features for n in names)
            / len(names)}


# ---------------------------------------------------------------------------------------------- error sources
class SimulatedLinear(nn.Module):
    """A float simulation of a planned ``QWAMLinear`` (Eq. 9 with Eq. 2/3) in which the 4-bit rounding of the
    activations and of the weights can be switched on separately (fp32, branch kept exact).

    ``y = (W̃_res)_qᵀ (x̃_res)_q + branch + b`` with ``x̃ = H diag(s)⁻¹x``; ``_q`` is Eq. 2 when enabled.
    ``plan.extra["deflate_weight"] = False`` rounds ``W̃`` instead of ``W̃⊥`` on an ASP layer (same function in
    exact arithmetic, other rounding).
    """

    def __init__(self, linear: nn.Linear, plan: Any, *, quantize_activations: bool, quantize_weights: bool,
                 group_size: int = 32):
        super().__init__()
        f = (lambda k, d=None: plan.get(k, d)) if isinstance(plan, dict) else (lambda k, d=None: getattr(plan, k, d))
        self.smooth = f("smooth")
        self.block = int(f("hadamard_block", 1) or 1) if f("rotate", True) else 1
        if f("rotate", True) and self.block == 1:
            self.block = ops.hadamard_block_size(linear.in_features)
        self.basis, low = f("basis"), f("lowrank")
        self.deflate = bool(f("deflate", True))
        self.qa, self.gs = quantize_activations, group_size
        wt = ops.transform_weight(linear.weight, self.smooth, self.block)
        self.down = self.up = None
        extra = f("extra", None) or {}
        if self.basis is not None:
            self.up, w_perp = ops.asp_split(wt, self.basis)
            # ASP rounds W̃⊥ (Eq. 9); extra["deflate_weight"]=False rounds W̃ instead — exact in float too,
            # since W̃ᵀx̃⊥ = W̃⊥ᵀx̃⊥ (an experiment, not a stored format)
            wt = w_perp if extra.get("deflate_weight", True) else wt
            self.down, self.deflate = self.basis.float(), True
        elif low is not None:
            self.down, self.up = low[0].float(), low[1].float()
            wt = wt - (self.down @ self.up).T
        self.w = self._q(wt) if quantize_weights else wt
        self.bias = None if linear.bias is None else linear.bias.detach().float()

    def _q(self, x: Tensor) -> Tensor:
        codes, scales = ops.quantize_groupwise(x, group_size=self.gs)
        return ops.dequantize_groupwise(codes, scales, self.gs)

    def forward(self, x: Tensor) -> Tensor:
        lead = x.shape[:-1]
        xt = ops.transform_activation(x.reshape(-1, x.shape[-1]).float(), self.smooth, self.block)
        y = 0.0
        if self.down is not None:
            p = xt @ self.down
            y = p @ self.up.float()
            if self.deflate:
                xt = xt - p @ self.down.T
        y = y + (self._q(xt) if self.qa else xt) @ self.w.T
        if self.bias is not None:
            y = y + self.bias
        return y.to(x.dtype).reshape(*lead, -1)


@torch.no_grad()
def error_decomposition(model: nn.Module, plans: dict[str, dict[str, Any]], samples: Sequence[dict], *,
                        seed: int = 0, num_inference_steps: int | None = None, adapter: Any = None
                        ) -> dict[str, dict[str, float]]:
    """Action NRMSE of each method's plan with only the activations (``a4``), only the weights (``w4``) or
    both (``w4a4``) rounded to 4 bits (:class:`SimulatedLinear` on every planned layer; layers a plan keeps
    float stay float). Separates what the AOG models (the activation residual δ of Eq. 5) from the weight
    rounding, which Eq. 5 does not see. ``plans``: ``{method: {layer: plan}}``."""
    import copy as _copy

    from qwam_hf.eval.fidelity import action_nrmse, generate_chunks, initial_noises
    from qwam_hf.wams.adapter import get_adapter

    adapter = get_adapter(model, adapter)
    ref = generate_chunks(model, samples, initial_noises(model, samples, seed, adapter), adapter=adapter,
                          num_inference_steps=num_inference_steps)
    out = {}
    for method, plan in plans.items():
        row = {}
        for tag, qa, qw in (("a4", True, False), ("w4", False, True), ("w4a4", True, True)):
            sim = _copy.deepcopy(model)
            for name, p in plan.items():
                if p.keep_float:
                    continue
                parent_name, _, child = name.rpartition(".")
                parent = sim.get_submodule(parent_name) if parent_name else sim
                setattr(parent, child, SimulatedLinear(model.get_submodule(name), p, quantize_activations=qa,
                                                       quantize_weights=qw))
            row[tag] = action_nrmse(sim, model, samples, seed, num_inference_steps, adapter=adapter, reference=ref)
        out[method] = row
    return out
