"""GPU timing of layer calls as a WAM runs them: CUDA-graph replays over cold weight copies.

At the tens of rows of action tokens a layer is a few microseconds of GPU work, less than a Python-side launch, and a
weight read twice in a row comes from L2. So each call is timed the way ``benchmarks/kernels_bench.py`` times it (and
``docs/kernels.md`` reports): a CUDA graph of at least ``min_calls`` calls that cycles over enough copies of the
weights to overflow L2 several times, replayed (``triton.testing.do_bench``), the median divided by the calls in the
graph. Needs Triton (present wherever the kernels run).

    n = cold_copies(weight_bytes)
    us = graph_time_us(lambda i: layers[i](x), n)
"""
from __future__ import annotations

import math
from typing import Callable

import torch

__all__ = ["cold_copies", "device_info", "graph_time_us"]

#: at most this many copies of one layer (memory), at least two (no weight is read twice in a row)
MAX_COPIES = 64


def device_info(device: torch.device | str | int | None = None) -> dict:
    """What a timing result names its card by: ``card`` (:func:`qwam_hf.plan.card_name`), ``device`` (the CUDA name),
    ``capability``, ``num_sms``, ``l2_bytes`` and the ``torch`` / ``triton`` versions, for ``device`` (the current
    CUDA device by default)."""
    import triton

    from qwam_hf.plan import card_name

    dev = torch.device("cuda") if device is None else device
    name = torch.cuda.get_device_name(dev)
    props = torch.cuda.get_device_properties(dev)
    return {"card": card_name(name), "device": name, "capability": list(torch.cuda.get_device_capability(dev)),
            "num_sms": props.multi_processor_count, "l2_bytes": props.L2_cache_size, "torch": torch.__version__,
            "triton": triton.__version__}


def cold_copies(bytes_each: float, device: torch.device | str | int | None = None, l2_multiple: float = 3.0) -> int:
    """How many copies of a ``bytes_each`` weight to cycle over so that together they are ``l2_multiple`` times the
    L2 of ``device`` (the current CUDA device by default): 2 to :data:`MAX_COPIES`."""
    if not bytes_each > 0:
        raise ValueError(f"bytes_each must be positive, got {bytes_each!r}")
    l2 = torch.cuda.get_device_properties(torch.device("cuda") if device is None else device).L2_cache_size
    return max(2, min(MAX_COPIES, math.ceil(l2_multiple * l2 / bytes_each)))


def graph_time_us(call: Callable[[int], object], n_copies: int, *, min_calls: int = 24, rep_ms: float = 60) -> float:
    """Median µs per call of ``call(i)``, ``i`` cycling over ``range(n_copies)``, captured as one CUDA graph.

    Every copy is called once first on a side stream (compilation, workspaces, per-weight checks happen outside the
    capture), then a graph of ``min_calls`` or more calls (a multiple of ``n_copies``) is captured and timed with
    ``triton.testing.do_bench`` (``rep_ms`` of replays, the median; L2 flushed before each) -- the numbers of
    ``benchmarks/kernels_bench.py`` and ``docs/kernels.md``.
    """
    if not torch.cuda.is_available():
        raise RuntimeError("graph_time_us needs a CUDA GPU")
    if n_copies < 1 or min_calls < 1 or not rep_ms > 0:
        raise ValueError(f"n_copies and min_calls must be >= 1 and rep_ms > 0, got {n_copies}, {min_calls}, {rep_ms}")
    import triton.testing

    n_calls = math.ceil(max(min_calls, n_copies) / n_copies) * n_copies
    side = torch.cuda.Stream()
    side.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(side):
        for i in range(n_copies):
            call(i)
    torch.cuda.current_stream().wait_stream(side)
    torch.cuda.synchronize()
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        for i in range(n_calls):
            call(i % n_copies)
    graph.replay()
    torch.cuda.synchronize()
    t_ms = triton.testing.do_bench(graph.replay, warmup=10, rep=rep_ms, return_mode="median")
    del graph
    return t_ms * 1e3 / n_calls
