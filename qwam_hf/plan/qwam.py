"""The Q-WAM plan (§4.2–4.3): smoothing, rotation, the action subspace, and which experts get it.

Per target layer ``ℓ`` (input width ``K``):

1. ``s = smooth_factors(act_absmax, W, α)`` (Eq. 3, App. B.1) and ``b = hadamard_block_size(K, cap)``;
2. the rotated AOG ``G̃ = H diag(s) Ĝ diag(s) H`` (§4.2) and its mass ``tr G̃ = Σ_j s_j² Ĝ_jj`` (Eq. 10);
3. experts (the adapter's partition of the targets; one expert ``"all"`` without one) are scored by action
   mass per added 16-bit value and selected (:mod:`qwam_hf.plan.experts`);
4. layers of protected experts get ``V`` = the top-``r`` eigenvectors of ``G̃`` (Eq. 7, ``eigh`` in float64)
   and their spectrum; the others get rank 0 (smoothing + rotation only).
"""
from __future__ import annotations

import fnmatch
from typing import Any, Sequence

import torch
from torch import nn

from qwam_hf.wams.adapter import find_adapter, skip_matches

from .experts import select_experts
from .types import LayerPlan, Plan


def plan_targets(model: nn.Module, config: Any, stats: Any, only: Sequence[str] | None = None
                 ) -> dict[str, nn.Linear]:
    """Layers to plan: ``only`` if given (each must be calibrated), else the calibrated layers (``stats.names``)
    filtered by ``config.targets`` and minus the ``modules_to_not_convert`` of the config and of the model's
    adapter (fnmatch, or a module's ancestor name). Validates group size."""
    modules = dict(model.named_modules())
    pats = getattr(config, "targets", None)
    skip = list(getattr(config, "modules_to_not_convert", None) or [])
    skip += list(getattr(find_adapter(model), "modules_to_not_convert", None) or [])
    if only is not None:
        missing = [n for n in only if n not in stats]
        if missing:
            raise ValueError(f"the calibration statistics have no entry for layer(s) {missing[:5]}: recalibrate "
                             "with them among the targets, or skip them (modules_to_not_convert)")
        names = list(only)
    else:
        names = [n for n in stats.names if not skip_matches(n, skip)]
        if pats:
            names = [n for n in names if any(fnmatch.fnmatchcase(n, p) for p in pats)]
    if not names:
        raise ValueError("no layer to plan: the calibration statistics cover none of the configured targets "
                         f"(targets={pats}, modules_to_not_convert={skip})")
    out = {}
    for n in names:
        mod = modules.get(n)
        if mod is None:
            raise ValueError(f"the calibration statistics name layer {n!r}, which the model does not have: they "
                             "were calibrated on a different model")
        if not isinstance(mod, nn.Linear):
            raise TypeError(f"layer {n!r} is a {type(mod).__name__}, not an nn.Linear")
        out[n] = mod
    stats.check_model(model, list(out))
    gs = int(getattr(config, "group_size", 32))
    bad = [n for n, m in out.items() if m.in_features % gs]
    if bad:
        raise ValueError(f"{len(bad)} layer(s) have in_features not divisible by group_size={gs}: "
                         + ", ".join(f"{n} (in_features={out[n].in_features})" for n in bad[:10])
                         + f". Skip them with modules_to_not_convert={bad!r}")
    return out


def _layer_value(config: Any, name: str, field: str, default: int) -> int:
    """``config.<field>_for(name)`` (QWAMConfig), else ``<field>_per_layer[name]`` over ``<field>`` (duck-typed
    configs)."""
    fn = getattr(config, f"{field}_for", None)
    if callable(fn):
        return int(fn(name))
    per = getattr(config, f"{field}_per_layer", None) or {}
    return int(per.get(name, getattr(config, field, default)))


def _rank_for(config: Any, name: str) -> int:
    return _layer_value(config, name, "rank", 32)


def hadamard_cap_for(config: Any, name: str) -> int:
    """Largest Hadamard block of layer ``name`` (``QWAMConfig.hadamard_cap_per_layer`` over ``hadamard_cap``)."""
    return _layer_value(config, name, "hadamard_cap", 1024)


def expert_groups(model: nn.Module, names: Sequence[str], experts: dict[str, list[str]] | None = None
                  ) -> dict[str, list[str]]:
    """Expert name -> planned layer names (adapter experts; ``{"all": names}`` without them)."""
    if experts is None:
        adapter = find_adapter(model)
        experts = getattr(adapter, "experts", None)
    if not experts:
        return {"all": list(names)}
    from qwam_hf.calib.stats import assign_experts

    groups = assign_experts(names, experts)
    return {e: ns for e, ns in groups.items() if ns}


def build_qwam_plan(model: nn.Module, config: Any, stats: Any, *, targets: Any = None,
                    experts: dict[str, list[str]] | None = None) -> Plan:
    """``{name: LayerPlan}`` for ``method="qwam"`` (module docstring).

    ``targets`` (names or ``{name: linear}``) restricts the plan to exactly these layers; by default every
    calibrated layer allowed by ``config.targets`` / ``config.modules_to_not_convert``. ``experts`` (expert ->
    fnmatch patterns) overrides the adapter's partition.
    """
    from qwam_hf import ops

    if stats is None:
        raise ValueError("method 'qwam' needs calibration statistics: pass stats=qwam_hf.calibrate(...) "
                         "or QWAMConfig(calibration='aog.safetensors')")
    targets = plan_targets(model, config, stats, only=None if targets is None else list(targets))
    alpha = float(getattr(config, "alpha", 0.5))
    method = getattr(config, "method", "qwam")

    smooth, block, mass, ranks = {}, {}, {}, {}
    for n, lin in targets.items():
        k = lin.in_features
        r = _rank_for(config, n)
        if r < 0 or r >= k:
            raise ValueError(f"rank {r} of layer {n!r} must be in [0, in_features={k}); lower QWAMConfig.rank or "
                             "set QWAMConfig.rank_per_layer for it")
        ranks[n] = r
        s = ops.smooth_factors(stats.act_absmax(n).to(lin.weight.device), lin.weight, alpha)
        smooth[n] = s
        block[n] = ops.hadamard_block_size(k, hadamard_cap_for(config, n))
        mass[n] = stats.trace(n, s.cpu())

    groups = expert_groups(model, list(targets), experts)
    expert_of = {n: e for e, ns in groups.items() for n in ns}
    emass = {e: sum(mass[n] for n in ns) for e, ns in groups.items()}
    ecost = {e: float(sum(ranks[n] * (targets[n].in_features + targets[n].out_features) for n in ns))
             for e, ns in groups.items()}
    selection = select_experts(emass, ecost, getattr(config, "asp_experts", "auto"))
    selection.layers = groups

    plan = Plan()
    for n, lin in targets.items():
        e = expert_of[n]
        protected = e in selection.protected
        r = ranks[n] if protected else 0
        basis = evals = None
        if r > 0:
            if stats.kind(n) == "trace":
                raise ValueError(
                    f"layer {n!r} (expert {e!r}) is protected but was calibrated with gramian='trace' (diagonal "
                    "only); recalibrate it with gramian='dense' or 'sketch', or set asp_experts explicitly"
                )
            dev = lin.weight.device if lin.weight.device.type != "meta" else None
            evals, vecs = stats.eigen(n, smooth[n], block[n], device=dev)
            evals = evals.cpu()
            if vecs.shape[1] < r:
                raise ValueError(f"layer {n!r}: its sketched AOG resolves only {vecs.shape[1]} directions, fewer "
                                 f"than rank={r}; recalibrate with a larger sketch_rank or lower the rank")
            basis = vecs[:, :r].to(device=lin.weight.device, dtype=torch.float32).contiguous()
        plan[n] = LayerPlan(name=n, method=method, smooth=smooth[n], rotate=True, hadamard_block=block[n],
                            basis=basis, rank=r, eigenvalues=evals, expert=e, mass=mass[n], protected=protected)
    plan.selection = selection
    return plan
