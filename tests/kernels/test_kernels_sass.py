"""benchmarks/kernels_sass.py: kernel 2 compiled for sm_90 ahead of time (no GPU), its main loop read from the SASS."""
import importlib.util
from pathlib import Path

import pytest

pytest.importorskip("triton")
SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "kernels_sass.py"


def _script():
    spec = importlib.util.spec_from_file_location("kernels_sass", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_sass_report_tells_wgmma_from_mma_sync():
    wg, ms = _script().main(["--shape", "1024,3072,16", "--config", "num_warps=4", "--config", "num_warps=2,kperm=0"])
    for rep in (wg, ms):
        assert rep["regs"] > 0 and rep["local_bytes"] == 0 and rep["shared_bytes"] > 0
        assert 0 < rep["loop_instructions"] < rep["instructions"] and rep["instr_per_code"] > 0
        assert rep["loop_ops"]["LDGSTS"] > 0 and rep["loop_ops"]["LOP3"] > 0  # cp.async weights, lop3 unpack
    # 4 warps: warpgroup MMAs, the x̂ tile stored to shared memory behind a fence in every K step; 2 warps: mma.sync
    assert wg["loop_ops"]["HGMMA"] > 0 and wg["loop_ops"]["HMMA"] == 0 and wg["loop_ops"]["MEMBAR"] > 0
    assert ms["loop_ops"]["HMMA"] > 0 and ms["loop_ops"]["HGMMA"] == 0 and ms["loop_ops"]["MEMBAR"] == 0


def test_sass_config_errors_name_the_field():
    with pytest.raises(SystemExit, match="unknown field 'warps'"):
        _script().parse_config("warps=2", {"num_warps": 4})
