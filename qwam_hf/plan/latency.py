"""Which layers to keep in 16 bit because the W4A4 kernels are slower than bf16 on them.

Issue 8 asks for "at least bf16 speed on 1024-wide layers, otherwise say so and let the planner keep them in
bf16". The shipped speed tables (``qwam_hf._kernels/speed_<card>.json``, made by ``benchmarks/speed_table.py``
from a ``benchmarks/results/kernels_<card>.json``) record, per measured ``(K, N, M)``, the time of bf16
``F.linear`` and of the whole quantized layer (kernel 1 + kernel 2) on one card: ``speed_h100.json`` and
``speed_h200.json``. The same layer can be faster quantized on one card and slower on the other (the H200's
faster HBM speeds up bf16 more than the launch-bound small-M kernels), so the table is chosen per card:
``card="h200"``, else the card this process runs on where a table for it ships, else the H100 table.

    keep = layers_slower_than_bf16(model, config, tokens=32)
    model = quantize_model(model, QWAMConfig(modules_to_not_convert=keep), stats)

Each layer at the rows it really sees in one denoising step of the action path (:func:`action_step_calls`,
traced on the meta device for the ``full`` presets; layers the step does not run are not judged):

    keep = layers_slower_than_bf16(model, config, tokens=action_step_rows(model, config))

``QWAM_SPEED_TABLE=/path/to/table.json`` (or ``speed_table=``) uses a table measured on another card; planning
on a CPU box for a robot with an H200: ``card="h200"`` (``qwam quantize --card h200``).
"""
from __future__ import annotations

import importlib.util
import json
import math
import numbers
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import torch
from torch import nn

__all__ = ["LayerCall", "action_step_calls", "action_step_rows", "card_name", "layers_slower_than_bf16",
           "load_speed_table", "shipped_cards", "speed_ratio"]

#: environment variable naming a speed table to use instead of the shipped one
SPEED_TABLE_ENV = "QWAM_SPEED_TABLE"
#: the card whose shipped table is used where no other is chosen (no ``card=``, no table for the current GPU)
DEFAULT_CARD = "h100"


def card_name(device_name: str) -> str:
    """The short card name of a CUDA device name, as in the table and result file names: ``"NVIDIA H100 80GB
    HBM3"`` -> ``"h100"``, ``"NVIDIA H200"`` -> ``"h200"``, anything else its first 16 letters and digits in lower
    case (``"NVIDIA L40S"`` -> ``"nvidial40s"``)."""
    if "H200" in device_name:
        return "h200"
    if "H100" in device_name:
        return "h100"
    return "".join(c for c in device_name.lower() if c.isalnum())[:16]


def _kernels_dir() -> Path:
    spec = importlib.util.find_spec("qwam_hf._kernels")  # locates the package without importing triton code
    locations = list(spec.submodule_search_locations or []) if spec is not None else []
    if not locations:
        raise FileNotFoundError("the shipped speed tables were not found: the package qwam_hf._kernels is not "
                                f"installed; pass speed_table= or set ${SPEED_TABLE_ENV}")
    return Path(locations[0])


def shipped_cards() -> list[str]:
    """The cards a speed table ships for (``speed_<card>.json`` in ``qwam_hf._kernels``), sorted."""
    return sorted(p.stem[len("speed_"):] for p in _kernels_dir().glob("speed_*.json"))


def _current_card() -> str | None:
    if not torch.cuda.is_available():
        return None
    return card_name(torch.cuda.get_device_name(torch.cuda.current_device()))


def _shipped_path(card: str | None) -> Path:
    if card is None:  # the GPU this runs on, where its table ships; else the default card's
        current = _current_card()
        card = current if current in shipped_cards() else DEFAULT_CARD
    elif not isinstance(card, str) or not card:
        raise ValueError(f"card must be a card name such as 'h100', got {card!r}")
    else:
        card = card.lower()
        if card not in shipped_cards():
            raise FileNotFoundError(f"no speed table ships for card {card!r} (shipped: {', '.join(shipped_cards())}); "
                                    "measure one on that GPU with `qwam bench --model <your WAM> --speed-table FILE` "
                                    f"and pass speed_table=FILE (qwam quantize --speed-table FILE) or set ${SPEED_TABLE_ENV}")
    return _kernels_dir() / f"speed_{card}.json"


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0


def _validate(table: Any, where: str) -> dict:
    """Normalized copy of ``table`` (``rows`` of ints k, n, m and a float ``ratio``); ``ValueError`` naming
    ``where`` and the first problem otherwise."""
    if not isinstance(table, Mapping):
        raise ValueError(f"speed table {where}: expected a JSON object with a 'rows' list, got {type(table).__name__}")
    rows = table.get("rows")
    if not isinstance(rows, list) or not rows:
        raise ValueError(f"speed table {where} has no rows: expected 'rows': [{{'k', 'n', 'm', 'ratio'}}, ...] "
                         "(make one with `qwam bench --speed-table`)")
    out, seen = [], set()
    for i, r in enumerate(rows):
        if not isinstance(r, Mapping):
            raise ValueError(f"speed table {where}: row {i} is not an object: {r!r}")
        dims = {}
        for key in ("k", "n", "m"):
            v = r.get(key)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"speed table {where}: row {i} needs a positive integer {key!r}, got {v!r}")
            dims[key] = v
        ratio = r.get("ratio")
        bf16, layer = r.get("bf16_us"), r.get("layer_us")
        timed = _number(bf16) and _number(layer)
        if ratio is None and timed:
            ratio = bf16 / layer
        if not _number(ratio):
            raise ValueError(f"speed table {where}: row {i} ({dims['k']}x{dims['n']}, M={dims['m']}) needs a "
                             f"positive 'ratio' (bf16_us / layer_us) or both timings, got ratio={ratio!r}")
        if timed and abs(ratio - bf16 / layer) > 0.01 * ratio:
            raise ValueError(f"speed table {where}: row {i} ({dims['k']}x{dims['n']}, M={dims['m']}) has "
                             f"ratio={ratio} but bf16_us / layer_us = {bf16 / layer:.4f}")
        key = (dims["k"], dims["n"], dims["m"])
        if key in seen:
            raise ValueError(f"speed table {where}: shape {key[0]}x{key[1]} at M={key[2]} appears twice")
        seen.add(key)
        out.append({**r, **dims, "ratio": float(ratio)})
    return {**table, "rows": out, "path": table.get("path", where)}


def load_speed_table(path: str | os.PathLike | None = None, *, card: str | None = None) -> dict:
    """Read and check a speed table (``benchmarks/speed_table.py`` writes them).

    ``path=None``: the shipped ``qwam_hf._kernels/speed_<card>.json`` of ``card`` (``"h100"``, ``"h200"``;
    :func:`shipped_cards`); with ``card=None``, ``$QWAM_SPEED_TABLE`` if set, else the table of the card this
    process's GPU is where one ships for it, else ``"h100"`` (also on a machine without a GPU). ``path`` wins
    over ``card``, ``card`` over ``$QWAM_SPEED_TABLE``.
    Returns the table as a dict (metadata, ``rows`` of ``{k, n, m, ratio, ...}``, ``path``).

    Raises:
        FileNotFoundError: the file does not exist (the message names it, and ``QWAM_SPEED_TABLE`` if it came
            from there), or no table ships for ``card`` (the message lists those that do).
        ValueError: the file is not JSON, or has no rows, or a row lacks a positive integer ``k`` / ``n`` /
            ``m`` or a positive ``ratio`` (or ``bf16_us`` and ``layer_us``), or repeats a shape.
    """
    source = ""
    if path is None:
        env = os.environ.get(SPEED_TABLE_ENV)
        if env and card is None:
            path, source = env, f" (from ${SPEED_TABLE_ENV})"
        else:
            path = _shipped_path(card)
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"speed table {p}{source} not found; make one on your GPU with "
                                f"`qwam bench --model <your WAM> --speed-table {p}`")
    try:
        data = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"speed table {p}{source} is not valid JSON: {e}") from None
    data = _validate(data, str(p))
    data["path"] = str(p)
    return data


def _table(speed_table: Any, card: str | None = None) -> dict:
    if speed_table is None or isinstance(speed_table, (str, os.PathLike)):
        return load_speed_table(speed_table, card=card)
    return _validate(speed_table, str(speed_table.get("path", "<dict>")) if isinstance(speed_table, Mapping)
                     else "<object>")


def _dist(a: int, b: int) -> float:
    return abs(math.log2(a) - math.log2(b))


def _nearest(rows: list, key, target: int) -> list:
    best = min(_dist(key(r), target) for r in rows)
    return [r for r in rows if _dist(key(r), target) <= best + 1e-12]


def _ratio(k: int, n: int, m: int, table: dict) -> float:
    rows = table["rows"]
    same = [r for r in rows if r["k"] == k and r["n"] == n]
    if same:  # a measured shape: its row at the nearest measured M
        return min(r["ratio"] for r in _nearest(same, lambda r: r["m"], m))
    # unmeasured: the rows at the nearest measured M (over the whole table), then the nearest weight bytes K*N
    at_m = _nearest(rows, lambda r: r["m"], m)
    return min(r["ratio"] for r in _nearest(at_m, lambda r: r["k"] * r["n"], k * n))


def _positive_int(v: Any, what: str) -> int:
    if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 1:
        raise ValueError(f"{what} must be a positive integer, got {v!r}")
    return int(v)


def speed_ratio(k: int, n: int, m: int, speed_table: Any = None, *, card: str | None = None) -> float:
    """Estimated speed of the quantized layer relative to bf16 (``bf16 time / quantized time``; < 1: slower)
    for ``in_features=k``, ``out_features=n`` and ``m`` tokens per call.

    From ``speed_table`` (a path, a dict from :func:`load_speed_table`, or ``None`` for the shipped table of
    ``card``, as :func:`load_speed_table` chooses it):

    - measured ``(k, n)``: the row of that shape at the nearest M measured for it (distance in log2 M: with
      64 and 256 measured, M = 100 uses 64; M = 128, equally far from both, takes the slower of the two);
    - unmeasured ``(k, n)`` (e.g. the 64- to 768-wide layers of the tiny reference WAMs): no interpolation
      between shapes. It takes the rows at the nearest measured M anywhere in the table, then among them the
      shape(s) with the nearest weight size ``K*N`` (log distance), and the *smallest* ratio of those (so
      1024x3072 and 3072x1024, equally near, give the slower of the two). Outside the measured range this
      extrapolates flat from the nearest edge; treat it as an estimate and measure the shape
      (``benchmarks/kernels_bench.py``) if the decision matters.
    """
    k, n, m = (_positive_int(v, name) for v, name in ((k, "k"), (n, "n"), (m, "m")))
    return _ratio(k, n, m, _table(speed_table, card))


def layers_slower_than_bf16(model: nn.Module, config: Any = None, *, tokens: int | Mapping[str, int],
                            speed_table: Any = None, card: str | None = None, margin: float = 1.0) -> list[str]:
    """Names of the layers ``quantize_model(model, config)`` would convert whose estimated quantized speed is
    below ``margin`` x bf16 at ``M = tokens``, in ``named_modules`` order.

    Targets are resolved exactly as ``quantize_model`` does (:func:`qwam_hf.convert.select_targets`: the
    config's ``targets``, else the model adapter's, minus ``modules_to_not_convert`` and tied layers), so
    layers the config already keeps are not listed again. Each target's ratio is :func:`speed_ratio` of its
    ``(in_features, out_features, tokens)``; shapes the table does not contain are estimated from the row with
    the nearest weight bytes (see :func:`speed_ratio`).

    Args:
        model: the float model.
        config: a ``QWAMConfig`` (or its dict; default ``QWAMConfig()``).
        tokens: M, the rows one call of each layer sees (batch x tokens, e.g. 32 action tokens for the
            action expert). Experts that see different M: call once per expert with
            ``QWAMConfig(targets=["action_expert.*"])`` etc., or pass a mapping layer name -> M such as
            :func:`action_step_rows` (layers missing from it are not judged, hence not listed).
        speed_table: path or loaded table; default ``$QWAM_SPEED_TABLE`` or the shipped table of ``card``.
        card: the card the model will run on (``"h100"``, ``"h200"``); default the GPU this process runs on where
            its table ships, else the H100 (see :func:`load_speed_table`).
        margin: keep layers with ratio < margin (1.0: any slowdown; 1.2: keep unless >= 20% faster).

    Returns:
        names for ``QWAMConfig(modules_to_not_convert=...)``; add the config's own
        ``modules_to_not_convert`` when building the new config, since they are not repeated here.

    Raises:
        ValueError: ``tokens`` not a positive integer (or a mapping to them), ``margin`` not positive, or a bad
            table.
        FileNotFoundError: the table file does not exist.
    """
    from qwam_hf.convert import select_targets

    what = "tokens (the M of each layer call: batch x tokens)"
    if isinstance(tokens, Mapping):
        rows = {str(n): _positive_int(m, f"{what} of layer {n!r}") for n, m in tokens.items()}
    else:
        rows = _positive_int(tokens, what)
    if isinstance(margin, bool) or not isinstance(margin, (int, float)) or not math.isfinite(margin) or margin <= 0:
        raise ValueError(f"margin must be a positive number, got {margin!r}")
    table = _table(speed_table, card)
    keep = []
    for name, lin in select_targets(model, config).items():
        m = rows.get(name) if isinstance(rows, dict) else rows
        if m is not None and _ratio(lin.in_features, lin.out_features, m, table) < margin:
            keep.append(name)
    return keep


# ------------------------------------------------------------------------------------ the action step's layers
@dataclass(frozen=True)
class LayerCall:
    """One call of a quantization target: the layer's name, its shape and the rows M of the call's input
    (all leading dimensions flattened: batch x tokens)."""
    name: str
    in_features: int
    out_features: int
    rows: int


def _example_observation(model: nn.Module, batch_size: int, device, dtype) -> tuple:
    cfg = model.config
    try:
        c, s = int(cfg.image_channels), int(cfg.image_size)
        p, e = int(cfg.proprio_dim), int(cfg.instruction_dim)
    except (AttributeError, KeyError, TypeError):
        raise TypeError(f"{type(model).__name__}.config lacks image_channels / image_size / proprio_dim / "
                        "instruction_dim: action_step_calls traces the reference WAMs' inference contract only") from None
    kw = dict(device=device, dtype=dtype)
    return (torch.zeros(batch_size, c, s, s, **kw), torch.zeros(batch_size, p, **kw), torch.zeros(batch_size, e, **kw))


def action_step_calls(model: nn.Module, config: Any = None, *, batch_size: int = 1) -> list[LayerCall]:
    """The quantization targets one denoising step of the action path calls, in call order, with their rows.

    Runs the reference WAM inference contract once -- ``cache = encode_conditioning(image, proprio,
    instruction)`` (not recorded: it runs once per chunk), then one ``action_velocity(actions, sigma, cache)``,
    the step Eq. 1 repeats ``num_inference_steps`` times -- with a forward hook on every target of
    :func:`qwam_hf.convert.select_targets` (``config`` as for ``quantize_model``). Inputs are zeros on the
    model's device: a ``full`` preset (built on the meta device) is traced without allocating memory, so this
    gives the upstream layer shapes and token counts (e.g. Fast-WAM: 300 action-expert calls per step, 240 at
    32 rows and the cross-attention keys / values at the 2 context rows). A layer called twice appears twice.
    This is the layer list of the paper's Fig. 5 block (``benchmarks/kernels_bench.py``).

    Raises:
        TypeError: the model has no ``encode_conditioning`` / ``action_velocity`` or its config lacks the
            observation sizes (a WAM of your own: time its layers with ``benchmarks/kernels_bench.py --shapes``).
        ValueError: ``batch_size`` not a positive integer.
    """
    from qwam_hf.convert import select_targets

    batch_size = _positive_int(batch_size, "batch_size")
    for fn in ("encode_conditioning", "action_velocity"):
        if not callable(getattr(model, fn, None)):
            raise TypeError(f"{type(model).__name__} has no {fn}(): action_step_calls traces the reference WAMs' "
                            "inference contract (encode_conditioning, then action_velocity per step)")
    param = next(model.parameters(), None)
    device = param.device if param is not None else torch.device("cpu")
    dtype = param.dtype if param is not None and param.is_floating_point() else torch.float32
    obs = _example_observation(model, batch_size, device, dtype)
    targets = select_targets(model, config)
    names = {id(mod): name for name, mod in targets.items()}
    calls: list[LayerCall] = []

    def record(mod, args, _out):
        x = args[0]
        calls.append(LayerCall(names[id(mod)], mod.in_features, mod.out_features, x.numel() // max(x.shape[-1], 1)))

    with torch.no_grad():
        cache = model.encode_conditioning(*obs)
        horizon, dim = int(model.config.action_horizon), int(model.config.action_dim)
        actions = torch.zeros(batch_size, horizon, dim, device=device, dtype=dtype)
        sigma = torch.ones(batch_size, device=device, dtype=dtype)
        hooks = [mod.register_forward_hook(record) for mod in targets.values()]
        try:
            model.action_velocity(actions, sigma, cache)
        finally:
            for h in hooks:
                h.remove()
    return calls


def action_step_rows(model: nn.Module, config: Any = None, *, batch_size: int = 1,
                     calls: list[LayerCall] | None = None) -> dict[str, int]:
    """``{layer name: rows}`` of :func:`action_step_calls` (a layer called several times: its largest M), the
    ``tokens=`` mapping of :func:`layers_slower_than_bf16`. ``calls``: that trace if already made (not traced again)."""
    out: dict[str, int] = {}
    for c in calls if calls is not None else action_step_calls(model, config, batch_size=batch_size):
        out[c.name] = max(out.get(c.name, 0), c.rows)
    return out
