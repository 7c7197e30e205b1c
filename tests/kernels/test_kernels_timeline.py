"""CPU tests of benchmarks/kernels_timeline.py's reduction: per-program stamps -> per-launch phase statistics."""
from __future__ import annotations

import pytest
import torch
from _kernel_cases import benchmark_module


def _script():
    return benchmark_module("kernels_timeline")


def _buf(rows, sms=None):
    """A stamp buffer: per program its four phases (and, with ``sms``, the SM in the last of its 8 slots)."""
    buf = torch.zeros(128, dtype=torch.int64)
    for i, row in enumerate(rows):
        buf[8 * i: 8 * i + 4] = torch.tensor(row)
        if sms is not None:
            buf[8 * i + 7] = sms[i]
    return buf


def test_phases_are_microseconds_from_the_first_program_start_of_any_launch():
    mod = _script()
    base = 1_700_000_000_000  # ns, as %globaltimer reads
    bufs = {
        "quant_p_partial_kernel": _buf([[base + 0, base + 2_000, 0, 0], [base + 500, base + 3_000, 0, 0]]),
        "quant_fast_kernel": _buf([[base + 1_000, base + 3_500, 0, base + 6_000],
                                   [base + 1_000, base + 3_500, 0, base + 7_000],
                                   [base + 2_000, base + 4_000, 0, base + 9_000]]),
        "w4a4_dq_gemm_kernel": torch.zeros(128, dtype=torch.int64),  # not launched: no program stamped
    }
    got = mod._phases(mod._stamps(bufs))
    assert set(got) == {"quant_p_partial_kernel", "quant_fast_kernel"}
    pp, qf = got["quant_p_partial_kernel"], got["quant_fast_kernel"]
    assert pp["programs"] == 2 and qf["programs"] == 3
    assert pp["start"] == (0.0, 0.0, 0.5) and pp["end"] == (2.0, 2.0, 3.0)  # (torch's median: the lower middle)
    assert qf["start"] == (1.0, 1.0, 2.0) and qf["waited"] == (3.5, 3.5, 4.0) and qf["end"] == (6.0, 7.0, 9.0)
    assert "loop" not in qf and "ready" not in qf  # slot 2 stamped by no program: the phase is left out


def test_placement_counts_the_kernel2_programs_that_waited_for_an_sm():
    """Kernel 2's programs that start after kernel 1's first main-launch program ends, and where they ran."""
    mod = _script()
    base = 1_700_000_000_000
    bufs = {
        "quant_p_partial_kernel": _buf([[base, base + 2_000, 0, 0]], sms=[5]),
        "quant_fast_kernel": _buf([[base + 500, base + 3_000, 0, base + 6_000],
                                   [base + 500, base + 3_000, 0, base + 7_000]], sms=[0, 1]),
        # four programs: two at once, one after kernel 1's first end (6 µs) on kernel 1's SM 0, one on SM 9
        "w4a4_dq_gemm_kernel": _buf([[base + 1_000, base + 7_500, base + 9_000, base + 9_500],
                                     [base + 1_000, base + 7_500, base + 9_000, base + 9_600],
                                     [base + 6_500, base + 7_500, base + 9_500, base + 10_000],
                                     [base + 7_000, base + 7_600, base + 9_800, base + 10_200]], sms=[2, 2, 0, 9]),
    }
    got = mod._placement(mod._stamps(bufs))
    assert got == {"late": 2, "late_beside_kernel1": 1, "kernel1_sms": 3, "max_per_sm": 2}
    no_main = {k: v for k, v in bufs.items() if k != "quant_fast_kernel"}
    assert mod._placement(mod._stamps(no_main)) is None  # one launch of kernel 1 missing
    row = {"k": 3072, "n": 12288, "m": 16, "span_us": 9.0, "replays": 12, "placement": got,
           "launches": {"w4a4_dq_gemm_kernel": {"programs": 4, "start": [0.0, 0.5, 6.5]}}}
    text = mod.markdown({"card": "h100", "device": "NVIDIA H100 80GB HBM3", "rows": [row]})
    assert ("3072×12288, M = 16: 2 kernel-2 programs started after kernel 1's first main-launch program ended (1 of them "
            "on an SM that held a kernel-1 program); kernel 1 on 3 SMs; at most 2 kernel-2 programs on one SM") in text


def test_stamp_layout_is_the_kernels():
    """The tool reads the buffers with the layout the kernels write (``_triton.common``)."""
    pytest.importorskip("triton")
    from qwam_hf._kernels._triton import common

    mod = _script()
    assert (mod.SLOTS, mod.SM_SLOT) == (common.STAMP_SLOTS.value, common.STAMP_SM.value)
    assert max(s for phases in mod.PHASES.values() for s in phases.values()) < mod.SM_SLOT < mod.SLOTS


def test_markdown_rows_name_each_launch_and_leave_its_missing_phases_empty():
    mod = _script()
    launches = {"quant_fast_kernel": {"programs": 3, "start": [1.0, 1.0, 2.0], "waited": [3.5, 3.5, 4.0],
                                      "end": [6.0, 7.0, 9.0]}}
    res = {"card": "h100", "device": "NVIDIA H100 80GB HBM3",
           "rows": [{"k": 3072, "n": 12288, "m": 16, "span_us": 9.0, "replays": 12, "launches": launches}]}
    text = mod.markdown(res)
    assert "median of 12 cold replays" in text
    assert "median of 12 warm replays" in mod.markdown(dict(res, warm=True))  # --warm: no L2 flush
    assert ("| 3072×12288 | 16 | 9.00 | quant_fast_kernel | 3 | 1.00 / 1.00 / 2.00 | -- | 3.50 / 3.50 / 4.00 | -- | "
            "6.00 / 7.00 / 9.00 |") in text.splitlines()


def test_flip_turns_one_switch_and_names_the_switches_on_a_wrong_name():
    from qwam_hf._kernels._tuning import GemmConfig

    mod = _script()
    cfg = GemmConfig(pdl=True)
    assert mod.flipped(cfg, "reduce_launch") == GemmConfig(pdl=True, reduce_launch=True)
    assert mod.flipped(cfg, "pdl") == GemmConfig(pdl=False)
    with pytest.raises(SystemExit, match=r"--flip: 'block_m' is not a switch of GemmConfig; choose from \[.*'reduce_launch'"):
        mod.flipped(cfg, "block_m")
    assert mod.flipped(GemmConfig(mode="materialize"), "pdl") == GemmConfig(mode="materialize")  # does not apply
    with pytest.raises(SystemExit, match="not a switch of GemmConfig"):  # before any GPU work
        mod.main(["--flip", "late"])
