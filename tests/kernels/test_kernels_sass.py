"""benchmarks/kernels_sass.py: kernel 2 compiled for sm_90 ahead of time (no GPU), its main loop read from the SASS."""
import dataclasses

import pytest
from _kernel_cases import benchmark_module

pytest.importorskip("triton")


def _script():
    return benchmark_module("kernels_sass")


def test_sass_report_tells_wgmma_from_mma_sync():
    # (the fused activation dequantize: the table's entry here takes x̂ ready from kernel 1)
    wg, ms = _script().main(["--shape", "1024,3072,16", "--config", "num_warps=4,act_prepass=0",
                             "--config", "num_warps=2,kperm=0,act_prepass=0"])
    for rep in (wg, ms):
        assert rep["regs"] > 0 and rep["shared_bytes"] > 0
        assert rep["stack_bytes"] == 0 and rep["spill_stores"] == rep["spill_loads"] == 0 and rep["local_bytes"] == 0
        assert 0 < rep["loop_instructions"] < rep["instructions"] and rep["instr_per_code"] > 0
        assert rep["loop_ops"]["LDGSTS"] > 0 and rep["loop_ops"]["LOP3"] > 0  # cp.async weights, lop3 unpack
    # 4 warps: warpgroup MMAs, the x̂ tile stored to shared memory behind a fence in every K step; 2 warps: mma.sync
    assert wg["loop_ops"]["HGMMA"] > 0 and wg["loop_ops"]["HMMA"] == 0 and wg["loop_ops"]["MEMBAR"] > 0
    assert ms["loop_ops"]["HMMA"] > 0 and ms["loop_ops"]["HGMMA"] == 0 and ms["loop_ops"]["MEMBAR"] == 0


def test_sass_report_reads_the_tma_loop():
    # the shipped 3072x12288 entry at M = 16 with the weight bytes through a TMA descriptor: the bulk copies replace
    # the weights' cp.async (the scales keep theirs), the loop found is the K loop (not the out-of-line retry loops
    # of the barrier waits, which branch back unconditionally), no spills, no wgmma operand hazard
    entry = "block_n=128,block_m=16,split_k=4,blocks_per_iter=2,num_warps=4,num_stages=3,act_prepass=1,pdl=1"
    ptr, tma = _script().main(["--shape", "3072,12288,16", "--config", entry, "--config", entry + ",tma=1"])
    assert tma["config"]["tma"] and not ptr["config"]["tma"]
    assert ptr["loop_ops"]["UTMALDG"] == 0 and tma["loop_ops"]["UTMALDG"] > 0
    assert 0 < tma["loop_ops"]["LDGSTS"] < ptr["loop_ops"]["LDGSTS"]
    assert tma["loop_ops"]["HGMMA"] == ptr["loop_ops"]["HGMMA"] > 0
    assert abs(tma["loop_instructions"] - ptr["loop_instructions"]) < 0.2 * ptr["loop_instructions"]
    for rep in (ptr, tma):
        assert rep["stack_bytes"] == 0 and rep["spill_stores"] == 0 and rep["mma_hazards"] == []


def test_sass_table_mode_reads_every_dequant_entry(tmp_path, monkeypatch):
    """--table: each dequant-mode entry of the table in use (here a two-entry table; the exact and the 8192-token
    entries are not kernel 2's dequant loop) as it is and with each --config over it."""
    import qwam_hf._kernels as K
    from qwam_hf._kernels._tuning import GemmConfig, TuningTable

    dq = GemmConfig(mode="dequant", block_n=64, block_m=16, split_k=2, blocks_per_iter=2, num_warps=4, num_stages=2)
    table = TuningTable()
    table.gemm.update({(1024, 1024, 16): dq, (1024, 1024, 32): dataclasses.replace(dq, mode="exact"),
                       (1024, 1024, 8192): dq})
    table.save(tmp_path / "t.json")
    monkeypatch.setenv("QWAM_KERNEL_TUNING", str(tmp_path / "t.json"))
    K.default_table.cache_clear()
    try:
        reps = _script().main(["--table", "--config", "num_stages=3"])
    finally:
        K.default_table.cache_clear()
    assert [r["shape"] for r in reps] == [[1024, 1024, 16]] * 2
    assert [r["config"]["num_stages"] for r in reps] == [2, 3] and all(r["mma_hazards"] == [] for r in reps)


def test_sass_report_counts_programs_per_sm():
    # M = 64 on 3072x12288: the 64-token tile's x̂ stages fill the shared memory of one program per SM (and so do its
    # registers at 8 warps); the shipped 32-token tile with 2 stages fits three, limited by its registers
    new, old = _script().main(["--shape", "3072,12288,64",
                               "--config", "block_m=32,num_warps=4,num_stages=2,blocks_per_iter=2",
                               "--config", "block_m=64,num_warps=8,num_stages=3,blocks_per_iter=4"])
    assert old["shared_bytes"] > 100_000
    assert (old["programs_per_sm"], old["occupancy_limit"]) == (1, "registers and shared memory")
    assert new["shared_bytes"] < 40_000 and (new["programs_per_sm"], new["occupancy_limit"]) == (3, "registers")


def test_programs_per_sm_rules():
    f = _script().programs_per_sm
    assert f(168, 25_600, 4) == (3, "registers")  # 168 regs -> 5,376 per warp: 12 warps of 4
    assert f(32, 0, 4) == (16, "registers and warps")  # 1,024 registers per warp: 64 warps, 16 programs of 4
    assert f(24, 0, 4) == (16, "warps")
    assert f(32, 0, 1) == (32, "programs")
    assert f(64, 113_000, 4) == (2, "shared memory")  # (113,000 + 1,024 reserved) x 2 <= 228 KB
    assert f(202, 20_000, 8) == (1, "registers")  # 202 -> 208 regs: 6,656 per warp, 9 warps


def test_sass_config_errors_name_the_field():
    with pytest.raises(SystemExit, match="unknown field 'warps'"):
        _script().parse_config("warps=2", {"num_warps": 4})


def test_quant_report_tells_butterflies_from_tensor_core_rotation():
    bf, tc = _script().main(["--kernel", "quant", "--shape", "1024,16", "--config", "", "--config", "butterfly=0"])
    assert bf["config"]["block_m"] == 1 and bf["config"]["butterfly"]  # the shipped config: one token per program
    for rep in (bf, tc):
        assert rep["regs"] > 0 and rep["stack_bytes"] == 0 and rep["spill_stores"] == 0 and rep["num_warps"] == 8
        assert rep["ops"]["BAR"] > 0 and rep["ops"]["SHFL"] > 0  # cross-warp reductions of the rank slices
    # butterflies: CUDA-core adds only; otherwise the rotation is two tf32x3 tensor-core products
    assert bf["ops"]["HMMA"] == 0 and tc["ops"]["HMMA"] > 0
    assert bf["instructions"] < tc["instructions"]
    # its footprint on an SM: 16 one-token programs x one 1024-block, registers x threads, the occupancy rule's count
    assert bf["programs"] == 16 and bf["registers_per_program"] == bf["regs"] * 32 * 8
    assert bf["programs_per_sm"] == _script().programs_per_sm(bf["regs"], bf["shared_bytes"], 8)[0] >= 1


def test_quant_report_refuses_the_many_token_kernel():
    with pytest.raises(SystemExit, match="not the few-token fast kernel"):
        _script().main(["--kernel", "quant", "--shape", "1024,8192"])


def test_tile_report_counts_programs_per_sm():
    """Kernel 1's many-token tile kernel on 16-token tiles: at 8 warps it holds the whole register file (one program per SM, and
    spills to the stack, which cuobjdump reports as STACK, not LOCAL) and the second Hadamard stage's tf32
    operands take > 128 KB of shared memory; a 128-register cap frees the registers but not the shared memory,
    and spills several times more."""
    base, capped = _script().main(["--kernel", "tile", "--shape", "3072,8192", "--config", "block_m=16,num_warps=8",
                                   "--config", "block_m=16,num_warps=8,max_registers=128"])
    assert base["regs"] > 200 and base["shared_bytes"] > 128 * 1024 and base["ops"]["HMMA"] > 0
    assert (base["programs_per_sm"], base["occupancy_limit"]) == (1, "registers and shared memory")
    assert capped["regs"] <= 128 and (capped["programs_per_sm"], capped["occupancy_limit"]) == (1, "shared memory")
    for rep in (base, capped):  # spill bytes and the STL / LDL that move them agree
        assert rep["stack_bytes"] > 0 and rep["spill_stores"] > 0 and rep["spill_loads"] > 0
    assert capped["stack_bytes"] > 4 * base["stack_bytes"] and capped["spill_stores"] > 4 * base["spill_stores"]
    # 8-token tiles at 4 warps: half the shared memory, two programs per SM (registers), about the same instructions
    # per token (4 warps x 8 tokens against 8 warps x 16)
    (half,) = _script().main(["--kernel", "tile", "--shape", "3072,8192", "--config", "block_m=8,num_warps=4"])
    assert half["shared_bytes"] < 72 * 1024 and (half["programs_per_sm"], half["occupancy_limit"]) == (2, "registers")
    per_token = lambda r, bm: r["instructions"] * r["num_warps"] / bm  # noqa: E731
    assert 0.9 < per_token(half, 8) / per_token(base, 16) < 1.15
    # Eq. 2's rounding is the conversion itself (cvt.rni: no FRND) and the smoothing reciprocals come from the host
    # (no per-channel division: the MUFU left are the group scales' reciprocals)
    for rep in (base, half):
        assert rep["ops"]["FRND"] == 0 and rep["ops"]["MUFU"] <= 8
    with pytest.raises(SystemExit, match="not the many-token tile kernel"):
        _script().main(["--kernel", "tile", "--shape", "3072,16"])


def _sass(*instrs, label=".L_x_1"):
    """nvdisasm-style lines: ``label:`` then one instruction per item, addresses 0x10 apart."""
    return [f"{label}:"] + [f"        /*{16 * (i + 1):04x}*/                   {t} ;" for i, t in enumerate(instrs)]


def test_mma_hazards_across_the_back_edge():
    """The K step's last HGMMA group left in flight when the loop branches back: the next iteration's load into its
    A registers (R40, R41 of R40..R43) comes before any WARPGROUP.DEPBAR (the Triton 3.6 pattern the dequant loop had
    until 2026-12-24); a wait before the branch, or the load in another register, is clean."""
    f = _script().mma_operand_hazards
    loop = ["LDS.64 R40, [R60]", "WARPGROUP.ARRIVE", "HGMMA.64x16x16.F32 R24, R40, gdesc[UR8], R24, gsb0"]
    hz = f(_sass(*loop, "@P0 BRA `(.L_x_1)"))
    assert len(hz) == 2 and all("A operand of the HGMMA at 0030" in h for h in hz)
    assert "writes R40" in hz[0] and "writes R41" in hz[1]
    assert f(_sass(*loop, "WARPGROUP.DEPBAR.LE gsb0, 0x0", "@P0 BRA `(.L_x_1)")) == []
    assert f(_sass("LDS.64 R50, [R60]", *loop[1:], "@P0 BRA `(.L_x_1)")) == []
    # a forward branch is not a loop: nothing runs after the HGMMA
    assert f(_sass(*loop, "@P0 BRA `(.L_x_2)") + [".L_x_2:"]) == []


def test_mma_hazards_follow_the_wait_groups():
    """``WARPGROUP.DEPBAR.LE gsb0, n`` retires all but the newest n groups; accumulator writes count too; a
    predicate-first destination (SHFL) is read from its second operand."""
    f = _script().mma_operand_hazards
    two = ["HGMMA.64x16x16.F32 R24, R40, gdesc[UR8], R24, gsb0", "HGMMA.64x16x16.F32 R32, R44, gdesc[UR8], R32, gsb0",
           "WARPGROUP.DEPBAR.LE gsb0, 0x1"]
    assert f(_sass(*two, "MOV R41, R2")) == []  # the older group is done
    (hz,) = f(_sass(*two, "MOV R45, R2"))
    assert hz.startswith("0040: MOV writes R45, the A operand of the HGMMA at 0020")
    (hz,) = f(_sass(two[0], "FADD R31, R2, R3"))  # R24..R31: the 64x16 fp32 accumulator
    assert "the accumulator of the HGMMA at 0010" in hz
    (hz,) = f(_sass(two[0], "SHFL.IDX PT, R43, R2, R3, R4"))
    assert "writes R43" in hz
    assert f(_sass(two[0], "STS.64 [R40], R2", "ISETP.GE.AND P0, PT, R40, R2, PT")) == []  # reads only


def test_shipped_configs_compile_without_spills_or_mma_hazards():
    """Every dequant-mode entry of the shipped kernel-2 table and every few-token kernel-1 entry compiles for sm_90
    with no register spills (the docs and the table's notes say so; a kernel change that makes them spill fails
    here, without a GPU). The many-token tile kernel's known spills stay small. No kernel writes a register an
    issued ``wgmma`` still reads (:func:`mma_operand_hazards`; the dequant loop did, 169 writes in the 3072x12288
    M = 16 entry, before ``_mma_done``)."""
    ks = _script()
    table = ks._kernels().default_table()
    checked = 0
    for (n, k, m), cfg in sorted(table.gemm.items()):
        if cfg.mode != "dequant":
            continue
        c = ks.gemm_fields(cfg)
        rep = ks.sass_report(ks.compile_gemm(c, (k, n, m)), c)
        assert rep["stack_bytes"] == 0 and rep["spill_stores"] == 0, (k, n, m, cfg)
        assert rep["mma_hazards"] == [], (k, n, m, cfg, rep["mma_hazards"][:3])
        checked += 1
    for (k, block, m, _), cfg in sorted(table.quant.items()):
        if cfg.transposed:
            rep = ks.quant_report(ks.compile_tile(ks.tile_fields(cfg), (k, m), block=block))
            assert rep["stack_bytes"] <= 128, (k, m, cfg, rep["stack_bytes"])
            assert rep["mma_hazards"] == [], (k, m, cfg)
        else:
            rep = ks.quant_report(ks.compile_quant(ks.quant_fields(cfg), (k, m), block=block))
            assert rep["stack_bytes"] == 0 and rep["spill_stores"] == 0, (k, m, cfg)
            assert rep["mma_hazards"] == [], (k, m, cfg)
        checked += 1
    assert checked >= 40
