"""From calibration statistics and a config to one :class:`LayerPlan` per target layer.

``build_plan(model, config, stats)`` dispatches on ``config.method`` through :data:`PLAN_BUILDERS`:
``"qwam"`` (§4.2–4.3: smoothing, block Hadamard, top-r eigenvectors of the rotated AOG on the experts chosen
by action mass per added 16-bit value) and the baselines of :mod:`qwam_hf.plan.baselines`; other methods
register their own builder with :func:`register_plan_builder` (same signature, same :class:`LayerPlan` fields).
"""
from __future__ import annotations

from typing import Any, Callable, Sequence

from torch import nn

from .experts import ExpertSelection, select_experts
from .latency import (LayerCall, action_step_calls, action_step_rows, card_name, layers_slower_than_bf16, load_speed_table,
                      shipped_cards, speed_ratio)
from .speed_table import build_speed_table
from .types import LayerPlan, Plan

PlanBuilder = Callable[[nn.Module, Any, Any], Plan]
#: method name -> ``builder(model, config, stats) -> Plan``
PLAN_BUILDERS: dict[str, PlanBuilder] = {}


def register_plan_builder(method: str, builder: PlanBuilder, *, replace: bool = False) -> None:
    """Register ``builder`` for ``config.method == method`` (raises if taken, unless ``replace``)."""
    if not callable(builder):
        raise TypeError(f"plan builder for {method!r} must be callable (model, config, stats) -> Plan")
    if method in PLAN_BUILDERS and not replace:
        raise ValueError(f"a plan builder for method {method!r} is already registered; pass replace=True")
    PLAN_BUILDERS[method] = builder


def build_plan(model: nn.Module, config: Any, stats: Any = None, **kwargs: Any) -> Plan:
    """``{layer name: LayerPlan}`` for ``config.method`` (see :data:`PLAN_BUILDERS`).

    ``kwargs`` (e.g. ``targets={name: linear}``, the exact layers to plan) go to the builder. Baseline
    builders live in :mod:`qwam_hf.plan.baselines` (registered when :mod:`qwam_hf.plan` is imported).
    """
    method = getattr(config, "method", "qwam")
    builder = PLAN_BUILDERS.get(method)
    if builder is None:
        raise ValueError(f"no plan builder for method {method!r}; registered: {sorted(PLAN_BUILDERS)} "
                         "(register one with qwam_hf.plan.register_plan_builder)")
    return builder(model, config, stats, **kwargs)


def paper_ratio_ranks(model: nn.Module, names: Sequence[str]) -> dict[str, int]:
    """Per-layer branch ranks ``r`` (Eq. 9) at the paper's ratio ``r/d``: ``r = 32`` on 1024-wide layers, i.e.
    ``max(2, round(32 d / 1024))`` for a layer with ``d`` input channels (a fixed ``r = 32`` would be half of a
    64-wide layer of the tiny reference WAMs). Use as ``QWAMConfig(rank_per_layer=paper_ratio_ranks(...))``."""
    return {n: max(2, round(32 * model.get_submodule(n).in_features / 1024)) for n in names}


from .qwam import build_qwam_plan  # noqa: E402  (registers "qwam")

register_plan_builder("qwam", build_qwam_plan)

from . import baselines  # noqa: E402,F401  (registers rtn, smoothquant, smooth_rotate, vidit_q, svdquant, ...)

__all__ = ["ExpertSelection", "LayerCall", "LayerPlan", "PLAN_BUILDERS", "Plan", "action_step_calls", "action_step_rows", "build_plan", "build_qwam_plan", "build_speed_table",
           "card_name", "layers_slower_than_bf16", "load_speed_table", "paper_ratio_ranks", "register_plan_builder",
           "select_experts", "shipped_cards", "speed_ratio"]
