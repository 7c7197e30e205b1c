"""One method table — method, precision, BPW, memory, action NRMSE, success — printed and written as JSON.

:func:`compare_methods` is what ``qwam eval`` and ``qwam demo`` run; :func:`add_eval_arguments` declares
the options of ``qwam eval``.
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import tempfile
import time
import warnings
from typing import TYPE_CHECKING, Any, Callable, Mapping, Sequence

if TYPE_CHECKING:  # torch loads inside the functions, so `qwam eval --help` stays fast
    from torch import nn

__all__ = ["METHOD_LABELS", "METHOD_ORDER", "PRECISION", "add_eval_arguments", "compare_methods",
           "format_table", "write_json", "write_text"]

#: the paper's row order (Table 1, then the ablation rows of Tables 3-5)
METHOD_ORDER = ("bf16", "rtn", "smoothquant", "smooth_rotate", "vidit_q", "svdquant", "qwam", "qwam_all",
                "qwam_svdquant")
METHOD_LABELS = {
    "bf16": "bf16 (upper bound)", "rtn": "per-group W4A4 (RTN)", "smoothquant": "SmoothQuant",
    "smooth_rotate": "+ smoothing and rotation", "vidit_q": "ViDiT-Q", "svdquant": "SVDQuant",
    "qwam": "Q-WAM", "qwam_all": "Q-WAM, ASP on every expert", "qwam_svdquant": "Q-WAM + SVDQuant weights",
}
PRECISION = {"bf16": "W16A16", "vidit_q": "W4A4 + 16-bit layers"}


def _fresh(model_factory: Callable[[], nn.Module] | nn.Module) -> nn.Module:
    from torch import nn

    return copy.deepcopy(model_factory) if isinstance(model_factory, nn.Module) else model_factory()


def compare_methods(
    model_factory: Callable[[], nn.Module] | nn.Module,
    methods: Sequence[str],
    stats: Any,
    samples: Sequence[dict],
    *,
    config: Any = None,
    seed: int = 0,
    num_inference_steps: int | None = None,
    adapter: Any = None,
    sensitivity_samples: Sequence[dict] | None = None,
    vidit_q_budget: float | None = None,
    success_fn: Callable[[nn.Module, str], float | None] | None = None,
    names: Sequence[str] | None = None,
    progress: Callable[[str], None] | None = None,
) -> list[dict[str, Any]]:
    """Quantize a fresh float model with each of ``methods`` and measure it.

    Args:
        model_factory: a float model (deep-copied per method) or a callable returning a fresh one.
        methods: names from :data:`METHOD_ORDER` (``"bf16"`` is the float model itself).
        stats: ``AOGStats`` (``None`` only for data-free methods).
        samples: held-out samples; every method sees the same conditioning and initial noise (``seed``).
        config: base ``QWAMConfig`` (rank, α, group size, ...).
        sensitivity_samples: calibration samples for ViDiT-Q's sensitivity analysis, when ``stats`` does not
            carry one already (never the held-out samples).
        vidit_q_budget: ViDiT-Q's 16-bit weight budget (default :data:`~qwam_hf.plan.baselines.VIDIT_Q_FLOAT_BUDGET`).
        success_fn: ``(model, method) -> success rate in %`` (the closed-loop benchmark), optional.
        names: the quantized blocks for BPW / memory (default: the adapter's targets).

    Returns one dict per method: ``method``, ``label``, ``precision``, ``bpw``, ``memory_gb``, ``bf16_gb``,
    ``memory_bytes``, ``nrmse``, ``success``, ``num_float_layers``, ``mean_rank``, ``seconds``.
    """
    from qwam_hf.eval.fidelity import action_nrmse, block_footprint, generate_chunks, initial_noises, quantize_method
    from qwam_hf.hf.config import QWAMConfig
    from qwam_hf.plan import baselines as B
    from qwam_hf.wams.adapter import get_adapter

    unknown = [m for m in methods if m not in METHOD_ORDER]
    if unknown:
        raise ValueError(f"unknown method(s) {unknown}; choose from {list(METHOD_ORDER)}")
    config = config or QWAMConfig()
    ref_model = _fresh(model_factory).eval()
    adapter = get_adapter(ref_model, adapter)
    names = list(names) if names is not None else list(adapter.resolve(ref_model))
    noises = initial_noises(ref_model, samples, seed, adapter)
    reference = generate_chunks(ref_model, samples, noises, adapter=adapter, num_inference_steps=num_inference_steps)
    vq_kwargs: dict[str, Any] = {}
    if vidit_q_budget is not None:
        vq_kwargs["float_budget"] = vidit_q_budget
    if "vidit_q" in methods and stats is not None and B.VIDIT_Q_METADATA_KEY not in stats.metadata \
            and sensitivity_samples:
        if progress:
            progress("vidit_q: sensitivity analysis (one generation per layer)")
        vq_kwargs["sensitivity"] = B.vidit_q_sensitivity(ref_model, sensitivity_samples, stats, config,
                                                         adapter=adapter, seed=seed + 1,
                                                         num_inference_steps=num_inference_steps)
    rows = []
    for method in methods:
        t0 = time.perf_counter()
        model = ref_model if method == "bf16" else _fresh(model_factory).eval()
        kw = vq_kwargs if method == "vidit_q" else {}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            model, _ = quantize_method(model, method, stats, config, **kw)
        fp = block_footprint(model, names)
        err = action_nrmse(model, ref_model, samples, seed, num_inference_steps, adapter=adapter, reference=reference)
        rows.append({
            "method": method, "label": METHOD_LABELS[method],
            "precision": PRECISION.get(method, "W4A4"), "bpw": fp["bpw"], "memory_gb": fp["gb"],
            "memory_bytes": fp["bytes"], "bf16_gb": fp["bf16_gb"], "nrmse": err,
            "success": success_fn(model, method) if success_fn is not None else None,
            "num_float_layers": fp["num_float"] if method != "bf16" else len(names), "mean_rank": fp["mean_rank"],
            "seconds": time.perf_counter() - t0,
        })
        if progress:
            progress(f"{method}: NRMSE {err:.4f}, {fp['bpw']:.2f} BPW")
    return rows


def format_table(rows: Sequence[Mapping[str, Any]], title: str = "", *, memory_unit: str = "MB") -> str:
    """A fixed-width text table of :func:`compare_methods` rows (memory in ``"MB"`` or ``"GB"``)."""
    scale = 1e6 if memory_unit == "MB" else 1e9
    head = f"{'method':<28} {'precision':<21} {'BPW':>6} {'Mem (' + memory_unit + ')':>9} {'NRMSE':>8} {'success':>8}"
    out = [title] if title else []
    out += [head, "-" * len(head)]
    for r in rows:
        succ = "" if r.get("success") is None else f"{r['success']:.1f}"
        mem = r["memory_bytes"] / scale if "memory_bytes" in r else r["memory_gb"] * 1e9 / scale
        out.append(f"{r['label']:<28} {r['precision']:<21} {r['bpw']:>6.2f} {mem:>9.3f} {r['nrmse']:>8.4f} {succ:>8}")
    return "\n".join(out)


def write_text(path: str | os.PathLike, text: str) -> str:
    """Write ``text`` atomically (temp file in the same folder + rename, mode 0644): the file is whole or absent."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=os.path.splitext(path)[1], dir=folder)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    return path


def write_json(path: str | os.PathLike, payload: Any) -> str:
    """Write ``payload`` as indented JSON atomically (:func:`write_text`); returns the path."""
    return write_text(path, json.dumps(payload, indent=1, sort_keys=False, default=_jsonable) + "\n")


def _jsonable(x: Any) -> Any:
    import torch

    if isinstance(x, torch.Tensor):
        return x.tolist()
    if isinstance(x, (set, tuple)):
        return list(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


# ---------------------------------------------------------------------------------------------- CLI entry
def add_eval_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Options of ``qwam eval`` (the lead's CLI adds them to its sub-parser)."""
    parser.add_argument("--model", default="fastwam:tiny",
                        help="a reference preset 'family:preset' (fastwam|imagewam|lingbot : tiny|small) or a "
                             "folder saved with save_pretrained")
    parser.add_argument("--methods", default=",".join(METHOD_ORDER[:7]),
                        help=f"comma-separated methods from {','.join(METHOD_ORDER)}")
    parser.add_argument("--calibration", default=None, help="AOGStats file (qwam calibrate); computed if missing")
    parser.add_argument("--num-samples", type=int, default=8, help="held-out samples (batches) for the NRMSE")
    parser.add_argument("--batch-size", type=int, default=2)
    parser.add_argument("--num-calib", type=int, default=8, help="calibration samples when --calibration is not given")
    parser.add_argument("--num-probes", type=int, default=12)
    parser.add_argument("--rank", type=int, default=32)
    parser.add_argument("--steps", type=int, default=None, help="Euler steps T (default: the model's)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default=None, help="write the table as JSON here")
    return parser
