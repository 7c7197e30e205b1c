"""Plans of the baseline methods and of the paper's ablation rows, over the same ``QWAMLinear`` machinery.

Every method of the paper's tables is a per-layer plan that :func:`qwam_hf.quantize_model` executes with
:meth:`qwam_hf.QWAMLinear.from_linear`, so all of them share one quantizer (Eq. 2, INT4, groups of 32, per
token for activations), one packed format and one checkpoint format:

================== ========================================================================================
method             per-layer plan
================== ========================================================================================
``rtn``            Eq. 2 only: per-group W4A4, no smoothing, no rotation, no branch (Table 3 "per-group W4A4")
``smoothquant``    SmoothQuant factor ``s`` with α (App. B.1, α = 0.5), no rotation, no branch
``smooth_rotate``  ``s`` and the block Hadamard ``H`` of Eq. 3, no branch (Table 3 "+ smoothing and rotation")
``vidit_q``        ViDiT-Q: token-wise dynamic activation quantization (the shared quantizer), static-dynamic
                   channel balancing (``s`` then ``H``), metric-decoupled mixed precision: the layers most
                   sensitive under two decoupled action metrics stay in 16 bit under a weight budget
``svdquant``       SVDQuant: ``s`` with α, no rotation, a rank-r 16-bit branch ``L₁L₂`` from the SVD of the
                   smoothed weight ``diag(s)W``; the 4-bit path quantizes ``diag(s)W − L₁L₂`` and reads the
                   whole smoothed activation (the branch does not deflate it)
``qwam_all``       Q-WAM with ASP on every expert (Table 4, "+ video / editing expert")
``qwam_svdquant``  Q-WAM with SVDQuant as the weight quantizer (Table 5): ASP fixed on the activation side,
                   the 4-bit weight is ``W̃⊥`` minus its own rank-r SVD branch
================== ========================================================================================

``qwam`` itself (AOG + ASP on the experts chosen by action mass, Eq. 5–10) is built by
:func:`qwam_hf.plan.build_plan`; this module only adds the others to :data:`qwam_hf.plan.PLAN_BUILDERS`.

A builder is ``builder(model, config, stats=None, *, targets=None) -> Plan`` (``{module name: LayerPlan}``,
made by :func:`layer_plan`); ``plan.keep_float`` means "leave this layer in 16 bit" (ViDiT-Q's mixed
precision).
"""
from __future__ import annotations

import copy
import warnings
from typing import Any, Callable, Mapping, Sequence

import torch
from torch import Tensor, nn

from qwam_hf import ops
from qwam_hf.plan.qwam import hadamard_cap_for
from qwam_hf.plan.types import LayerPlan, Plan

__all__ = [
    "BASELINE_BUILDERS", "VIDIT_Q_FLOAT_BUDGET", "VIDIT_Q_METRICS", "asp_svd_basis", "build_baseline_plan",
    "build_qwam_all", "build_qwam_svdquant", "build_rtn", "build_smooth_rotate", "build_smoothquant",
    "build_svdquant", "build_vidit_q", "decoupled_action_errors", "get_plan_builder", "layer_plan",
    "svd_branch", "vidit_q_select", "vidit_q_sensitivity",
]

#: ViDiT-Q mixed precision: share of the targeted weights that may stay in 16 bit (≈ +0.40 BPW over 4.5;
#: the paper's ViDiT-Q rows sit 0.41–0.76 BPW above its SmoothQuant rows)
VIDIT_Q_FLOAT_BUDGET = 0.035
#: the two decoupled metrics of the ViDiT-Q-style sensitivity analysis (see :func:`vidit_q_sensitivity`)
VIDIT_Q_METRICS = ("value", "temporal")
#: key under which :func:`vidit_q_sensitivity` results travel in ``AOGStats.metadata`` (saved with the stats)
VIDIT_Q_METADATA_KEY = "vidit_q_sensitivity"


def layer_plan(name: str, method: str, *, in_features: int, config: Any = None, smooth: Tensor | None = None,
               rotate: bool = True, basis: Tensor | None = None, lowrank: tuple[Tensor, Tensor] | None = None,
               deflate: bool = True, keep_float: bool = False, expert: str | None = None) -> LayerPlan:
    """A :class:`qwam_hf.plan.LayerPlan` for a baseline layer (rank and Hadamard block derived).

    ``keep_float=True`` (ViDiT-Q's mixed precision: leave the layer in 16 bit) is ``plan.keep_float``;
    ``quantize_model`` and :func:`qwam_hf.eval.apply_plans` skip such layers.
    """
    block = ops.hadamard_block_size(in_features, hadamard_cap_for(config, name)) if rotate else 1
    rank = int(basis.shape[1]) if basis is not None else int(lowrank[0].shape[1]) if lowrank is not None else 0
    return LayerPlan(name=name, method=method, smooth=smooth, rotate=rotate, hadamard_block=block, basis=basis,
                     rank=rank, expert=expert, lowrank=lowrank, deflate=deflate if rank else True,
                     protected=basis is not None, keep_float=bool(keep_float))


# ---------------------------------------------------------------------------------------------- helpers
def _field(plan: Any, name: str, default: Any = None) -> Any:
    if isinstance(plan, Mapping):
        return plan.get(name, default)
    return getattr(plan, name, default)


def _targets(model: nn.Module, config: Any, targets: Mapping[str, nn.Linear] | None) -> dict[str, nn.Linear]:
    if targets is not None:
        return dict(targets)
    from qwam_hf.convert import select_targets

    return select_targets(model, config)


def _need_stats(method: str, stats: Any, what: str) -> None:
    if stats is None:
        raise ValueError(
            f"method {method!r} needs calibration statistics (stats=AOGStats) for {what}; run "
            "qwam_hf.calibrate(...) first or pass QWAMConfig(calibration='aog.safetensors'). "
            "The data-free methods are 'rtn' and 'smooth_rotate'."
        )


def _smooth(name: str, linear: nn.Linear, stats: Any, alpha: float) -> Tensor:
    """SmoothQuant factor of App. B.1 from the calibrated ``max|X_j|`` of this layer."""
    return ops.smooth_factors(stats.act_absmax(name).to(linear.weight.device), linear.weight.detach(), alpha)


def _check_rank(name: str, rank: int, d_in: int, field_name: str = "QWAMConfig.rank") -> None:
    if not isinstance(rank, int) or isinstance(rank, bool) or rank < 0:
        raise ValueError(f"{field_name} for layer {name!r} must be a non-negative integer, got {rank!r}")
    if rank >= d_in:
        raise ValueError(
            f"{field_name}={rank} for layer {name!r} must be smaller than its in_features={d_in}: a rank-{rank} "
            f"branch would keep the whole layer in 16 bit. Lower {field_name}, set rank_per_layer for this layer, "
            "or skip it (modules_to_not_convert)"
        )


def svd_branch(weight: Tensor, smooth: Tensor | None, rank: int, block: int = 1) -> tuple[Tensor, Tensor]:
    """SVDQuant's rank-``r`` branch of the transformed weight ``W̃ = H diag(s) W`` (paper layout ``in × out``).

    ``W̃ ≈ U_r Σ_r Y_rᵀ``; returned as ``down = U_r Σ_r^½`` (``in × r``) and ``up = Σ_r^½ Y_rᵀ`` (``r × out``),
    the split that balances the 16-bit range of both factors. Computed in float64. ``weight`` is torch layout.
    """
    k = weight.shape[1]
    _check_rank("<weight>", rank, k)
    if rank == 0:
        raise ValueError("svd_branch needs rank >= 1")
    w_t = ops.transform_weight(weight.detach().to(torch.float64), None if smooth is None else smooth.double(), block)
    u, s, vh = torch.linalg.svd(w_t.T, full_matrices=False)  # (in, out) = U diag(s) Vh
    root = s[:rank].sqrt()
    return (u[:, :rank] * root).float().contiguous(), (root[:, None] * vh[:rank]).float().contiguous()


def asp_svd_basis(weight: Tensor, smooth: Tensor | None, block: int, basis: Tensor, rank: int) -> Tensor:
    """Table 5's weight side under ASP: ``[V, U_r]`` with ``U_r`` the top-``r`` left singular vectors of
    ``W̃⊥ = (I − VVᵀ)W̃`` (Eq. 9).

    ``W̃⊥``'s column space is orthogonal to ``V``, so ``[V, U_r]`` is orthonormal and ``QWAMLinear`` with this
    basis computes ``(VᵀW̃)ᵀVᵀx̃ + (U_rᵀW̃⊥)ᵀU_rᵀx̃ + Q4(R)ᵀQ4(x̃⊥⊥)`` with ``R = W̃⊥ − U_rΣ_rY_rᵀ``: the 16-bit
    weight branch and the 4-bit residual weight are exactly SVDQuant's decomposition of ``W̃⊥``; the 4-bit
    activation additionally loses its ``U_r`` component, which ``R`` does not read in float arithmetic.
    """
    k = weight.shape[1]
    v = basis.detach().to(torch.float64)
    _check_rank("<weight>", v.shape[1] + rank, k, "ASP rank + SVD rank")
    w_t = ops.transform_weight(weight.detach().to(torch.float64), None if smooth is None else smooth.double(), block)
    _, resid = ops.asp_split(w_t, v)  # (out, in) = W̃⊥ in torch layout
    u, _, _ = torch.linalg.svd(resid.T, full_matrices=False)
    u = u[:, :rank]
    u = u - v @ (v.T @ u)  # remove round-off along V, re-orthonormalise
    u, _ = torch.linalg.qr(u)
    return torch.cat([v, u], dim=1).float().contiguous()


def _expert_of(model: nn.Module) -> Callable[[str], str | None]:
    try:
        from qwam_hf.wams.adapter import get_adapter

        adapter = get_adapter(model)
    except (ImportError, TypeError, ValueError, AttributeError):
        return lambda name: None

    def of(name: str) -> str | None:
        try:
            return adapter.expert_of(name)
        except ValueError:
            return None

    return of


# ---------------------------------------------------------------------------------------------- builders
def build_rtn(model: nn.Module, config: Any, stats: Any = None, *, targets=None) -> Plan:
    """Per-group RTN W4A4 (Eq. 2 only): no smoothing, no rotation, no branch. Data-free."""
    expert = _expert_of(model)
    return Plan({n: layer_plan(n, "rtn", in_features=lin.in_features, config=config, rotate=False, expert=expert(n))
                 for n, lin in _targets(model, config, targets).items()})


def build_smoothquant(model: nn.Module, config: Any, stats: Any = None, *, targets=None) -> Plan:
    """SmoothQuant W4A4: ``s_j = max|X_j|^α / max|W_:,j|^(1-α)`` (App. B.1, α = ``config.alpha``), no rotation."""
    _need_stats("smoothquant", stats, "the activation maxima max|X_j| of the smoothing factor")
    expert = _expert_of(model)
    return Plan({
        n: layer_plan(n, "smoothquant", in_features=lin.in_features, config=config,
                        smooth=_smooth(n, lin, stats, config.alpha), rotate=False, expert=expert(n))
        for n, lin in _targets(model, config, targets).items()
    })


def build_smooth_rotate(model: nn.Module, config: Any, stats: Any = None, *, targets=None) -> Plan:
    """Smoothing + block Hadamard rotation (Eq. 3; QuaRot-style), no branch: Table 3's middle row.

    Without statistics only the rotation is applied (a data-free variant)."""
    expert = _expert_of(model)
    return Plan({
        n: layer_plan(n, "smooth_rotate", in_features=lin.in_features, config=config,
                        smooth=None if stats is None else _smooth(n, lin, stats, config.alpha), rotate=True,
                        expert=expert(n))
        for n, lin in _targets(model, config, targets).items()
    })


def build_svdquant(model: nn.Module, config: Any, stats: Any = None, *, targets=None) -> Plan:
    """SVDQuant: α-migration smoothing, no Hadamard, rank-``r`` 16-bit branch from the SVD of the smoothed
    weight, the residual quantized W4A4; the branch reads the smoothed activation without deflating it."""
    _need_stats("svdquant", stats, "the activation maxima of its smoothing (α migration)")
    expert = _expert_of(model)
    tg = _targets(model, config, targets)
    _check_ranks(config, tg)
    plans = Plan()
    for n, lin in tg.items():
        rank = config.rank_for(n)
        s = _smooth(n, lin, stats, config.alpha)
        lowrank = svd_branch(lin.weight, s, rank, block=1) if rank else None
        plans[n] = layer_plan(n, "svdquant", in_features=lin.in_features, config=config, smooth=s, rotate=False,
                                lowrank=lowrank, deflate=False, expert=expert(n))
    return plans


def _qwam_plans(model: nn.Module, config: Any, stats: Any, targets) -> dict[str, Any]:
    """Q-WAM's own plan (``method="qwam"``) from the planning module."""
    cfg = copy.deepcopy(config)
    cfg.method = "qwam"
    tg = _targets(model, cfg, targets)
    _check_ranks(cfg, tg)
    from qwam_hf.plan import PLAN_BUILDERS

    plans = PLAN_BUILDERS["qwam"](model, cfg, stats)
    missing = [n for n in tg if n not in plans]
    if missing:
        raise ValueError(f"the Q-WAM plan has no entry for target layer(s) {missing[:5]}: the calibration "
                         "statistics do not cover them; recalibrate or skip them (modules_to_not_convert)")
    return {n: plans[n] for n in tg}


def _all_experts(model: nn.Module) -> list[str]:
    from qwam_hf.wams.adapter import get_adapter

    try:
        return list(get_adapter(model).experts)
    except TypeError as e:
        raise ValueError(f"'qwam_all' protects every expert, but the model has no WAMAdapter: {e}") from None


def _rebuild(n: str, p: Any, method: str, lin: nn.Linear, config: Any, expert: str | None, **over: Any) -> LayerPlan:
    kw = dict(smooth=_field(p, "smooth"), rotate=bool(_field(p, "rotate", True)), basis=_field(p, "basis"),
              lowrank=_field(p, "lowrank"), deflate=bool(_field(p, "deflate", True)),
              keep_float=bool(_field(p, "keep_float", False)),
              expert=_field(p, "expert") or expert)
    kw.update(over)
    plan = layer_plan(n, method, in_features=lin.in_features, config=config, **kw)
    for key in ("eigenvalues", "mass"):
        if getattr(p, key, None) is not None:
            setattr(plan, key, getattr(p, key))
    return plan


def build_qwam_all(model: nn.Module, config: Any, stats: Any = None, *, targets=None) -> Plan:
    """Table 4: Q-WAM with ASP on every expert (``asp_experts`` = all experts of the adapter)."""
    _need_stats("qwam_all", stats, "the AOG of every layer")
    cfg = copy.deepcopy(config)
    cfg.asp_experts = _all_experts(model)
    tg = _targets(model, cfg, targets)
    expert = _expert_of(model)
    return Plan({n: _rebuild(n, p, "qwam_all", tg[n], cfg, expert(n))
                 for n, p in _qwam_plans(model, cfg, stats, targets).items()})


def _check_ranks(config: Any, targets: Mapping[str, nn.Linear]) -> None:
    for n, lin in targets.items():
        _check_rank(n, config.rank_for(n), lin.in_features)


def build_qwam_svdquant(model: nn.Module, config: Any, stats: Any = None, *, targets=None) -> Plan:
    """Table 5: Q-WAM with SVDQuant as the weight quantizer.

    Layers with ASP get the orthonormal basis :func:`asp_svd_basis` ``[V, U_r]`` (rank ``2r``); layers
    without ASP (the unprotected expert) get SVDQuant's non-deflating rank-``r`` branch of ``W̃`` in Q-WAM's
    smoothed + rotated coordinates. The SVD rank is ``config.rank_for(name)``.
    """
    _need_stats("qwam_svdquant", stats, "the AOG and the activation maxima")
    tg = _targets(model, config, targets)
    expert = _expert_of(model)
    out = Plan()
    for n, p in _qwam_plans(model, config, stats, targets).items():
        lin = tg[n]
        rank = config.rank_for(n)
        over: dict[str, Any] = {}
        if rank and not _field(p, "keep_float", False):
            rotate = bool(_field(p, "rotate", True))
            block = ops.hadamard_block_size(lin.in_features, hadamard_cap_for(config, n)) if rotate else 1
            smooth, basis = _field(p, "smooth"), _field(p, "basis")
            if basis is not None:
                _check_rank(n, basis.shape[1] + rank, lin.in_features, "QWAMConfig.rank (ASP rank + SVD rank)")
                over["basis"] = asp_svd_basis(lin.weight, smooth, block, basis, rank)
            else:
                over["lowrank"] = svd_branch(lin.weight, smooth, rank, block)
                over["deflate"] = False
        out[n] = _rebuild(n, p, "qwam_svdquant", lin, config, expert(n), **over)
    return out


# ---------------------------------------------------------------------------------------------- ViDiT-Q
def _generate(model: nn.Module, sample: dict, noise: Tensor, adapter: Any, steps: int | None) -> Tensor:
    if steps is not None and hasattr(model, "encode_conditioning") and hasattr(model, "generate_actions"):
        from qwam_hf.wams.common import OBS_KEYS

        obs = {k: sample[k] for k in OBS_KEYS if k in sample}
        extra = {k: v for k, v in sample.items() if k.startswith("video_noise")}
        return model.generate_actions(model.encode_conditioning(**obs, **extra), noise, num_inference_steps=steps)
    return adapter.action_fn(model, sample, noise)


def _noises(adapter: Any, samples: Sequence[dict], seed: int) -> list[Tensor]:
    g = torch.Generator().manual_seed(int(seed))
    out = []
    for s in samples:
        shape = tuple(adapter.noise_shape(s))
        first = next((v for v in s.values() if isinstance(v, Tensor)), None)
        out.append(torch.randn(shape, generator=g).to(device=first.device if first is not None else "cpu"))
    return out


def decoupled_action_errors(actions: Sequence[Tensor], reference: Sequence[Tensor]) -> dict[str, float]:
    """The two decoupled metrics of the ViDiT-Q-style analysis, over a list of ``(B, h, d_a)`` chunks.

    ``value``: ``Σ‖â − a‖² / Σ‖a‖²`` (how far the actions move, the analogue of ViDiT-Q's per-frame quality
    metrics); ``temporal``: the same on the first differences along the horizon ``a_{t+1} − a_t`` (the
    smoothness of the chunk, the analogue of its temporal-consistency metrics).
    """
    num_v = den_v = num_t = den_t = 0.0
    for a_q, a in zip(actions, reference):
        a_q, a = a_q.double(), a.double()
        num_v += float((a_q - a).square().sum())
        den_v += float(a.square().sum())
        if a.shape[-2] > 1:
            d_q, d = a_q.diff(dim=-2), a.diff(dim=-2)
            num_t += float((d_q - d).square().sum())
            den_t += float(d.square().sum())
    return {"value": num_v / max(den_v, 1e-30), "temporal": num_t / max(den_t, 1e-30)}


@torch.no_grad()
def vidit_q_sensitivity(
    model: nn.Module,
    samples: Sequence[dict],
    stats: Any,
    config: Any = None,
    *,
    adapter: Any = None,
    seed: int = 0,
    num_inference_steps: int | None = None,
    targets: Mapping[str, nn.Linear] | None = None,
) -> dict[str, dict[str, float]]:
    """ViDiT-Q's metric-decoupled sensitivity analysis, mapped onto a WAM.

    Each target layer is quantized alone with ViDiT-Q's own W4A4 recipe (smoothing + rotation, per-token
    dynamic activations), the action chunks of ``samples`` are generated with fixed initial noise, and the
    change is measured with each metric of :func:`decoupled_action_errors` separately. This is a ViDiT-Q
    metric (end-to-end output change per layer and per metric), not the AOG. Cost: one generation of the
    samples per target layer.

    Returns ``{layer: {"value": .., "temporal": .., "numel": weights}}``; store it with
    ``stats.metadata["vidit_q_sensitivity"] = result`` to have :func:`build_vidit_q` use it.
    """
    from qwam_hf.hf.config import QWAMConfig
    from qwam_hf.layer import QWAMLinear
    from qwam_hf.wams.adapter import get_adapter

    config = config or QWAMConfig(method="vidit_q")
    _need_stats("vidit_q", stats, "the smoothing of its static channel balancing")
    if not samples:
        raise ValueError("vidit_q_sensitivity needs at least one sample")
    adapter = get_adapter(model, adapter)
    tg = _targets(model, config, targets)
    noises = _noises(adapter, samples, seed)
    ref = [_generate(model, s, z, adapter, num_inference_steps) for s, z in zip(samples, noises)]
    out: dict[str, dict[str, float]] = {}
    for name, lin in tg.items():
        q = QWAMLinear.from_linear(lin, smooth=_smooth(name, lin, stats, config.alpha), rotate=True, config=config,
                                   name=name)
        parent_name, _, child = name.rpartition(".")
        parent = model.get_submodule(parent_name) if parent_name else model
        setattr(parent, child, q)
        try:
            acts = [_generate(model, s, z, adapter, num_inference_steps) for s, z in zip(samples, noises)]
        finally:
            setattr(parent, child, lin)
        out[name] = {**decoupled_action_errors(acts, ref), "numel": int(lin.weight.numel())}
    return out


def vidit_q_select(sensitivity: Mapping[str, Mapping[str, float]], budget: float = VIDIT_Q_FLOAT_BUDGET,
                   metrics: Sequence[str] = VIDIT_Q_METRICS, total_weights: int | None = None) -> list[str]:
    """Metric-decoupled mixed precision: the layers kept in 16 bit.

    Each metric ranks the layers by its own sensitivity and receives an equal share of the budget (a
    fraction of ``total_weights``, default the weights of the layers in ``sensitivity``); each metric takes
    layers from its ranking, most sensitive first, skipping any that would overrun its share. A layer chosen
    by an earlier metric is not counted twice.
    """
    if not 0.0 <= budget < 1.0:
        raise ValueError(f"ViDiT-Q float budget must be a fraction in [0, 1), got {budget!r}")
    if not sensitivity:
        return []
    missing = [m for m in metrics if any(m not in v for v in sensitivity.values())]
    if missing:
        raise ValueError(f"ViDiT-Q sensitivity lacks metric(s) {missing}; recompute it with vidit_q_sensitivity")
    total = float(total_weights if total_weights is not None else sum(v["numel"] for v in sensitivity.values()))
    share = budget * total / len(metrics)
    kept: list[str] = []
    for metric in metrics:
        spent = 0.0
        for name in sorted(sensitivity, key=lambda n: -float(sensitivity[n][metric])):
            if float(sensitivity[name][metric]) <= 0.0:
                break
            n = float(sensitivity[name]["numel"])
            if name in kept:
                continue
            if spent + n > share:
                continue
            kept.append(name)
            spent += n
    return kept


def build_vidit_q(model: nn.Module, config: Any, stats: Any = None, *, targets=None,
                  sensitivity: Mapping[str, Mapping[str, float]] | None = None,
                  float_budget: float = VIDIT_Q_FLOAT_BUDGET) -> Plan:
    """ViDiT-Q W4A4: smoothing + block Hadamard on every layer (static-dynamic channel balancing),
    per-token dynamic activation quantization (the shared quantizer), and metric-decoupled mixed precision
    (:func:`vidit_q_select`) from ``sensitivity`` or ``stats.metadata["vidit_q_sensitivity"]``.

    Without a sensitivity analysis it warns and builds ViDiT-Q without mixed precision.
    """
    _need_stats("vidit_q", stats, "the activation maxima of its static channel balancing")
    tg = _targets(model, config, targets)
    if sensitivity is None:
        sensitivity = getattr(stats, "metadata", {}).get(VIDIT_Q_METADATA_KEY)
    if sensitivity is None:
        warnings.warn(
            "vidit_q: no sensitivity analysis found (stats.metadata['vidit_q_sensitivity']); building ViDiT-Q "
            "without mixed precision. Run qwam_hf.plan.baselines.vidit_q_sensitivity(model, samples, stats) first.",
            stacklevel=2,
        )
        kept: set[str] = set()
    else:
        unknown = [n for n in sensitivity if n not in tg]
        if unknown:
            raise ValueError(f"ViDiT-Q sensitivity names layers that are not targets: {unknown[:5]}")
        kept = set(vidit_q_select({n: sensitivity[n] for n in tg if n in sensitivity}, float_budget,
                                  total_weights=sum(lin.weight.numel() for lin in tg.values())))
    expert = _expert_of(model)
    return Plan({
        n: layer_plan(n, "vidit_q", in_features=lin.in_features, config=config,
                        smooth=_smooth(n, lin, stats, config.alpha), rotate=True, keep_float=n in kept,
                        expert=expert(n))
        for n, lin in tg.items()
    })


# ---------------------------------------------------------------------------------------------- registry
BASELINE_BUILDERS: dict[str, Callable[..., Plan]] = {
    "rtn": build_rtn,
    "smoothquant": build_smoothquant,
    "smooth_rotate": build_smooth_rotate,
    "vidit_q": build_vidit_q,
    "svdquant": build_svdquant,
    "qwam_all": build_qwam_all,
    "qwam_svdquant": build_qwam_svdquant,
}


def get_plan_builder(method: str) -> Callable[..., dict[str, Any]]:
    """The plan builder of ``method`` (baselines here, ``"qwam"`` from :mod:`qwam_hf.plan`)."""
    if method in BASELINE_BUILDERS:
        return BASELINE_BUILDERS[method]
    if method == "qwam":
        return lambda model, config, stats=None, *, targets=None: _qwam_plans(
            model, config, _req(stats), targets)
    known = ["qwam", *BASELINE_BUILDERS]
    raise ValueError(f"unknown quantization method {method!r}; known methods: {known}")


def _req(stats):
    _need_stats("qwam", stats, "the AOG (Eq. 6) and the activation maxima")
    return stats


def build_baseline_plan(model: nn.Module, method: str, config: Any, stats: Any = None, **kw) -> dict[str, Any]:
    """``get_plan_builder(method)(model, config, stats, **kw)``."""
    return get_plan_builder(method)(model, config, stats, **kw)


def _register() -> None:
    """Add the builders to :data:`qwam_hf.plan.PLAN_BUILDERS` (``build_plan`` dispatches on ``config.method``)."""
    from qwam_hf.plan import PLAN_BUILDERS

    for k, v in BASELINE_BUILDERS.items():
        PLAN_BUILDERS.setdefault(k, v)


_register()
