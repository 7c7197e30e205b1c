"""CPU tests of the ahead-of-time tuning tables (pure Python, no GPU, no Triton)."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from qwam_hf._kernels import _tuning
from qwam_hf._kernels._tuning import GemmConfig, QuantConfig, TuningTable

from _kernel_cases import kernels_bench_module, kernels_candidates_module


@pytest.mark.parametrize("m, bucket", [(1, 1), (2, 16), (16, 16), (17, 32), (64, 64), (65, 128), (1000, 1024), (8192, 8192), (10**6, 8192)])
def test_m_bucket(m, bucket):
    assert _tuning.m_bucket(m) == bucket


def test_m_bucket_rejects_zero():
    with pytest.raises(ValueError, match="positive"):
        _tuning.m_bucket(0)


@pytest.mark.parametrize("m", [1, 3, 16, 17, 64, 256, 1000, 8192])
@pytest.mark.parametrize("n, k", [(3072, 1024), (1024, 3072), (4096, 1024), (1024, 4096), (12288, 3072), (3072, 14336), (160, 96), (1056, 1056)])
def test_heuristics_are_valid(m, n, k):
    for mode in _tuning.GEMM_MODES:
        g = _tuning.heuristic_gemm_config(m, n, k, mode=mode)
        g.validate()
        assert g.mode == mode
        if mode == "materialize":  # no tiles: bf16 workspaces + cuBLAS
            continue
        if mode == "fp8":  # opt-in, many tokens: one K pass per output tile, K tiles of 64 or 128
            assert g.split_k == 1 and g.blocks_per_iter in (1, 2)
            continue
        assert g.block_m >= min(16, m) and g.split_k >= 1
        if m <= 64:  # small M: split-K fills the GPU with weight-streaming programs
            tiles = -(-n // g.block_n)
            assert tiles * g.split_k >= min(132, tiles * max(1, k // 128))
            if mode == "dequant":  # whole K tiles per split and no empty split
                nblk = -(-k // 64)
                bps = -(-(-(-nblk // g.split_k)) // g.blocks_per_iter) * g.blocks_per_iter
                assert (g.split_k - 1) * bps < nblk
    for block in (1, 32, 1024 if k % 1024 == 0 else 32):
        for has_p in (False, True):
            for mode in _tuning.QUANT_MODES:
                q = _tuning.heuristic_quant_config(m, k, block, has_p, mode=mode).validate()
                assert q.chunk >= block and q.chunk >= 64
                if q.mode == "fast" and q.transposed:  # many tokens: the tile kernel, 8-token tiles past 4096
                    assert block in _tuning.TRANSPOSED_BLOCKS and (m >= _tuning.TILE_FROM_M or (
                        m > 64 and m * -(-k // block) >= _tuning.TILE_FROM_TOKEN_BLOCKS))
                    assert (q.block_m, q.num_warps) == ((8, 4) if m > 4096 else (16, 8)) and q.chunk == block
                elif q.mode == "fast":
                    assert block in _tuning.FAST_QUANT_BLOCKS and q.block_m <= (4 if m > 64 else 8)
                    assert q.chunk == max(block, 256) if block > 1 else q.chunk == 256
                elif has_p:
                    assert q.block_m >= 16
            # blocks the fast path cannot take get the exact kernel
            if block not in _tuning.FAST_QUANT_BLOCKS:
                assert _tuning.heuristic_quant_config(m, k, block, has_p).mode == "exact"


def test_table_lookup_roundtrip(tmp_path):
    t = TuningTable()
    t.device = "NVIDIA H100 80GB HBM3"
    t.gemm[(3072, 3072, 64)] = GemmConfig(block_n=64, block_m=64, split_k=4, prefetch=False, num_warps=8, num_stages=2)
    t.quant[(3072, 1024, 16, True)] = QuantConfig(block_m=16, chunk=1024, split=True, num_warps=8)
    path = tmp_path / "table.json"
    t.save(path)
    t2 = TuningTable.load(path)
    assert t2.device == t.device
    assert t2.gemm_config(40, 3072, 3072) == t.gemm[(3072, 3072, 64)]  # 40 -> bucket 64
    assert t2.gemm_config(16, 3072, 3072) == _tuning.heuristic_gemm_config(16, 3072, 3072)  # missing -> heuristic
    assert t2.quant_config(9, 3072, 1024, True) == t.quant[(3072, 1024, 16, True)]
    assert t2.to_dict() == t.to_dict()


def test_split_quant_config_falls_back_when_grid_too_large():
    t = TuningTable()
    t.quant[(14336, 1024, 8192, True)] = QuantConfig(block_m=16, chunk=1024, split=True, num_warps=8)
    assert t.quant_config(8192, 14336, 1024, True, num_sms=132).split is False


def test_bad_table_version_and_fields(tmp_path):
    p = tmp_path / "t.json"
    p.write_text(json.dumps({"version": 99, "gemm": {}, "quant": {}}))
    with pytest.raises(ValueError, match="version 99"):
        TuningTable.load(p)
    p.write_text(json.dumps({"version": 1, "gemm": {"1,2,16": {"block_n": 128, "bogus": 1}}, "quant": {}}))
    with pytest.raises(ValueError, match="bogus"):
        TuningTable.load(p)
    p.write_text("{not json")
    with pytest.raises(ValueError, match="cannot read"):
        TuningTable.load(p)


@pytest.mark.parametrize("bad", [dict(block_n=48), dict(block_m=8), dict(split_k=0), dict(num_warps=3), dict(num_stages=0),
                                 dict(mode="int4"), dict(blocks_per_iter=8), dict(mode="dequant", blocks_per_iter=16),
                                 dict(mode="dequant", prefetch=True), dict(max_registers=300), dict(max_registers=16),
                                 dict(act_prepass=True), dict(mode="dequant", act_prepass=True, online_scale=True),
                                 dict(mode="fp8", blocks_per_iter=4), dict(mode="fp8", split_k=2),
                                 dict(mode="fp8", pdl=True), dict(mode="fp8", reduce_launch=True)])
def test_gemm_config_validation(bad):
    with pytest.raises(ValueError):
        GemmConfig(**bad).validate()


@pytest.mark.parametrize("m, k, tile", [(128, 1024, False), (512, 1024, False), (513, 1024, True), (128, 3072, False),
                                        (256, 3072, True), (128, 4096, False), (256, 4096, True), (128, 14336, True),
                                        (64, 14336, False)])
def test_mid_token_defaults_follow_the_h100_search(m, k, tile):
    """Between 65 and 512 tokens (H100, 2026-12-25): kernel 1's tile kernel where tokens x Hadamard blocks reach
    768 (K = 3072 / 4096 from 256 tokens, K = 14336 from 128), else the fast kernel with at most 4 tokens per program
    (butterflies); kernel 2's materialize mode from 129 tokens wherever the table has no entry."""
    q = _tuning.heuristic_quant_config(m, k, 1024, True)
    assert q.transposed is tile, q
    if not tile:
        assert q.block_m <= (4 if m > 64 else 8) and (q.butterfly or m <= 64), q
    empty = _tuning.TuningTable()
    assert (empty.gemm_config(m, 3072, k).mode == "materialize") is (m >= 129)


def test_flipped_turns_one_switch_where_it_applies():
    """GemmConfig.flipped (the tuner's flip:<field> and the timeline's --flip): one switch, None where it cannot
    apply, and an error listing the switches for any other name."""
    dq = GemmConfig(mode="dequant", online_scale=True, pdl=True)
    assert dq.flipped("act_prepass") == GemmConfig(mode="dequant", act_prepass=True, pdl=True)  # (excludes online_scale)
    assert dq.flipped("reduce_launch") == GemmConfig(mode="dequant", online_scale=True, pdl=True, reduce_launch=True)
    assert GemmConfig(mode="exact").flipped("act_prepass") is None
    assert GemmConfig(mode="materialize").flipped("pdl") is None
    assert dq.flipped("tma") == GemmConfig(mode="dequant", online_scale=True, pdl=True, tma=True).validate()
    assert GemmConfig(mode="exact").flipped("tma") is None
    with pytest.raises(ValueError, match=r"'split_k' is not a switch of GemmConfig; choose from \[.*'reduce_launch'"):
        dq.flipped("split_k")
    with pytest.raises(ValueError, match="GemmConfig.tma is a dequant-mode option"):
        GemmConfig(mode="exact", tma=True).validate()


def test_fp8_mode_is_never_a_default():
    """The opt-in fp8 mode (coarser error bound) comes only from the mode switch, a config or a table entry: no
    heuristic, shipped table entry or default tuning candidate picks it."""
    for m in (16, 1024, 8192):
        assert _tuning.default_table().gemm_config(m, 12288, 3072).mode != "fp8"
        assert _tuning.heuristic_gemm_config(m, 12288, 3072).mode != "fp8"
    assert all(c.mode != "fp8" for c in _tuning.default_table().gemm.values())
    kc = kernels_candidates_module()
    assert all(c.mode != "fp8" for c in kc.large_m_candidates(8192, 12288, 3072))
    fp8 = [c.validate() for c in kc.large_m_candidates(8192, 12288, 3072, fp8=True) if c.mode == "fp8"]
    assert len(fp8) == len(kc.FP8_TILES)


@pytest.mark.parametrize("bad", [dict(block_m=3), dict(chunk=32), dict(mode="approx"), dict(mode="fast", block_m=32),
                                 dict(rank_chunk=3), dict(rank_chunk=64)])
def test_quant_config_validation(bad):
    with pytest.raises(ValueError):
        QuantConfig(**bad).validate()


def test_v_before_wait_is_a_flag_the_heuristic_sets_at_one_token_per_program():
    with pytest.raises(ValueError, match="QuantConfig.v_before_wait=1 must be True or False"):
        QuantConfig(v_before_wait=1).validate()
    for m, k, want in ((16, 3072, True), (64, 3072, False), (16, 14336, False)):  # 1, 2, 2 tokens per program
        q = _tuning.heuristic_quant_config(m, k, 1024, True)
        assert q.v_before_wait is want and (q.block_m == 1) is want, (m, k, q)
    assert not _tuning.heuristic_quant_config(1000, 3072, 1024, True).v_before_wait  # the tile kernel: no wait
    # the shipped H100 table: on at one token per program; at two where the layers ran faster with it (K = 14336,
    # M = 32 on 4 warps, K = 3072 at M = 64: --tune-what quant_layer); off at four (K = 14336, M = 64)
    table = _tuning.TuningTable.load(Path(_tuning.__file__).parent / "tuning_h100.json")
    assert table.quant[(3072, 1024, 16, True)].v_before_wait and table.quant[(14336, 1024, 16, True)].v_before_wait
    q32, q64 = table.quant[(14336, 1024, 32, True)], table.quant[(14336, 1024, 64, True)]
    assert (q32.block_m, q32.num_warps, q32.v_before_wait) == (2, 4, True)
    assert (q64.block_m, q64.v_before_wait) == (4, False)
    assert table.quant[(3072, 1024, 64, True)].block_m == 2 and table.quant[(3072, 1024, 64, True)].v_before_wait


def test_transposed_tiles_take_8_or_16_tokens():
    for bm in (8, 16):
        QuantConfig(mode="fast", block_m=bm, transposed=True).validate()
    for bad in (dict(mode="fast", block_m=4), dict(mode="exact", block_m=16)):
        with pytest.raises(ValueError, match="transposed is a fast-mode option for block_m=8 or 16"):
            QuantConfig(transposed=True, **bad).validate()


def test_old_tables_without_mode_fields_load_as_exact(tmp_path):
    """Tables written before the fast paths existed have no ``mode``: they keep meaning the exact kernels."""
    p = tmp_path / "old.json"
    p.write_text(json.dumps({"version": 1, "gemm": {"3072,3072,16": {"block_n": 128, "block_m": 16, "split_k": 4}},
                             "quant": {"3072,1024,16,1": {"block_m": 16, "chunk": 1024, "split": True, "num_warps": 8}}}))
    t = TuningTable.load(p)
    assert t.gemm_config(16, 3072, 3072).mode == "exact"
    assert t.quant_config(16, 3072, 1024, True).mode == "exact"
    assert t.gemm_config(16, 4096, 4096).mode == "dequant"  # missing -> heuristics (fast paths)


def test_shipped_table_parses():
    _tuning.default_table.cache_clear()
    t = _tuning.default_table()
    for cfg in list(t.gemm.values()) + list(t.quant.values()):
        cfg.validate()


def test_bench_candidates_are_valid_and_include_the_many_token_paths():
    """The ahead-of-time search (benchmarks/kernels_bench.py --tune; its search space: kernels_candidates.py) offers
    only valid configurations, and at many tokens the opt-in paths (materialize, transposed tiles), so a tune on the
    GPU decides them by measurement."""
    kb, kc = kernels_bench_module(), kernels_candidates_module()
    large = kc.large_m_candidates(8192, 12288, 3072)
    quant = kc.quant_candidates(8192, 3072, 1024)
    for c in large + kc.small_m_candidates(16, 12288, 3072) + quant + kc.quant_candidates(16, 3072, 1024):
        c.validate()
    assert any(c.mode == "materialize" for c in large)
    assert {(c.block_m, c.num_warps) for c in quant if c.transposed} == {(16, 8), (16, 16), (8, 4)}
    assert not any(c.transposed for c in kc.quant_candidates(16, 3072, 1024))  # small M: not offered
    assert not any(c.transposed for c in kc.quant_candidates(8192, 3072, 256))  # 256-blocks: not supported
    # a search cut short by its deadline has timed the table's entry first, then the tile kernels at many tokens
    n_tiles = sum(c.transposed for c in quant)
    assert all(c.transposed for c in quant[:n_tiles]) and len(set(quant)) == len(quant)
    cur = _tuning.QuantConfig(block_m=4, chunk=1024, split=False, num_warps=8, mode="fast", rank_chunk=16)
    ordered = kb.first_the_table(cur, quant)
    assert ordered[0] == cur and ordered.count(cur) == 1 and set(ordered) == set(quant) | {cur}
    # small M: the splits whose grid is one wave at 2 / 3 / 4 programs per SM are searched (3072x12288, 128-row
    # tiles: 96 tiles, splits 2, 4 and 5), with the running exponent and the activation pre-pass as options
    small = kc.small_m_candidates(16, 12288, 3072)
    tile128 = {c.split_k for c in small if (c.block_n, c.num_warps, c.blocks_per_iter) == (128, 4, 2)}
    assert {2, 4, 5} <= tile128
    assert kc._one_wave_splits(16, 12288, 3072, 128, 16, 2) == {2, 4, 5}
    assert any(c.online_scale for c in small) and any(c.act_prepass for c in small)
    assert {c.block_m for c in small if c.mode == "dequant"} == {16} and all(c.num_stages > 2 for c in small)
    # from 32 tokens also 2 stages and tiles of half the heuristic's tokens (x̂ from kernel 1 only), each valid
    mid = kc.small_m_candidates(64, 12288, 3072)
    for c in mid:
        c.validate()
    half = [c for c in mid if c.mode == "dequant" and c.block_m == 32]
    assert half and all(c.act_prepass and not c.online_scale for c in half)
    assert any(c.num_stages == 2 and c.block_m == 64 for c in mid) and any(c.num_stages == 2 for c in half)
    # x̂ from kernel 1 on 128-wide 4-warp tiles also with the register caps that fit one more program per SM
    caps = {c.max_registers for c in small if c.act_prepass and (c.block_n, c.num_warps) == (128, 4)}
    assert caps == {0, *kc.REGISTER_CAPS} == {0, 128, 168}
    assert {c.max_registers for c in half if c.block_n == 128 and c.num_warps == 4} == {0, 128, 168}
    # 65-128 tokens: also the M = 64 searches' winning tile (x̂ ready, 128 x 32, 4 warps) and its 64-token twin on
    # 8 warps, on 2-4 stages and the one-wave splits
    at128 = [c for c in kc.large_m_candidates(128, 3072, 3072) if c.act_prepass]
    assert {(c.block_n, c.block_m, c.num_warps, c.blocks_per_iter) for c in at128} == {(128, 32, 4, 2), (128, 64, 8, 2)}
    assert {(c.split_k, c.num_stages) for c in at128 if c.block_m == 32} == {(s, st) for s in (1, 2, 4, 5)
                                                                             for st in (2, 3, 4)}
    assert {c.split_k for c in at128 if c.block_m == 64} == {1, 2, 5}  # one wave at 1 / 2 programs per SM
    # 129-1024 tokens: the large tiles with x̂ ready (8 warps, 3 / 4 stages), split 1 and the one-wave splits; none
    # past 1024
    at256 = [c.validate() for c in kc.large_m_candidates(256, 3072, 3072) if c.act_prepass]
    assert {(c.block_n, c.block_m, c.num_warps) for c in at256} == {(128, 64, 8), (128, 128, 8), (256, 64, 8)}
    assert {(c.block_n, c.block_m, c.split_k, c.num_stages) for c in at256} == (
        {(128, 64, s, st) for s in (1, 2, 3, 4) for st in (3, 4)}
        | {(bn, bm, s, st) for bn, bm in ((128, 128), (256, 64)) for s in (1, 2) for st in (3, 4)})
    at1024 = [c for c in kc.large_m_candidates(1024, 12288, 3072) if c.act_prepass]
    assert {c.split_k for c in at1024 if c.block_m == 128 or c.block_n == 256} == {1}
    assert {c.split_k for c in at1024 if (c.block_n, c.block_m) == (128, 64)} == {1, 2, 3, 4}
    assert not any(c.act_prepass for c in kc.large_m_candidates(8192, 3072, 3072))
    # --tune searches the shapes in priority order, then the other --shapes asked for (a user's own layers)
    assert kb.tune_order([(512, 2048), (3072, 3072), (3072, 12288)]) == [(3072, 12288), (3072, 3072), (512, 2048)]


def test_bench_tune_only_entries_against_themselves():
    """``--tune-only cap:128,168`` times each table entry against itself with each register cap (none for the modes
    that take no cap); a wrong ``flip:`` / ``cap:`` is refused before any GPU work, with what to give instead."""
    kb = kernels_bench_module()
    cur = GemmConfig(block_n=128, block_m=16, split_k=4, mode="dequant", act_prepass=True)
    assert kb.capped(cur, "128,168") == [GemmConfig(block_n=128, block_m=16, split_k=4, mode="dequant",
                                                    act_prepass=True, max_registers=r) for r in (128, 168)]
    assert kb.capped(GemmConfig(mode="materialize"), "128") == []
    kb.check_tune_only(("cap:128,168",))
    kb.check_tune_only(("flip:pdl",))
    kb.check_tune_only(("act_prepass=True", "num_stages=2|block_m=32"))
    with pytest.raises(ValueError, match="'nope' is not a switch of GemmConfig; choose from"):
        kb.check_tune_only(("flip:nope",))
    with pytest.raises(ValueError, match="'cap:12x': give register caps 32-255 separated by commas"):
        kb.check_tune_only(("cap:12x",))
    with pytest.raises(ValueError, match="'cap:300': give register caps 32-255"):
        kb.check_tune_only(("cap:300",))
    with pytest.raises(ValueError, match="'cap:128' takes the table's entries as they are: give it alone"):
        kb.check_tune_only(("cap:128", "act_prepass=True"))
    with pytest.raises(SystemExit, match="'flip:nope' is not|'nope' is not a switch"):
        kb.main(["--tune", "--tune-only", "flip:nope"])  # before any GPU work: no CUDA needed to get this message


def test_table_fields_of_earlier_releases():
    """A table written before GemmConfig.l2_prefetch was removed still loads where the field is off; on, it is
    refused with a message that names the field and what to do."""
    from qwam_hf._kernels import _tuning

    entry = dict(block_n=128, block_m=16, split_k=4, mode="dequant", l2_prefetch=False)
    data = dict(version=_tuning.TABLE_VERSION, device="x", gemm={"12288,3072,16": entry}, quant={})
    t = _tuning.TuningTable(data)
    assert t.gemm[(12288, 3072, 16)] == _tuning.GemmConfig(block_n=128, block_m=16, split_k=4, mode="dequant")
    data["gemm"]["12288,3072,16"] = dict(entry, l2_prefetch=True)
    with pytest.raises(ValueError, match=r"GemmConfig.l2_prefetch=True .*no longer supported.*--tune"):
        _tuning.TuningTable(data)
    # the release points of kernel 2 (removed after 348a67b): tables of that release carry both, off
    data["gemm"]["12288,3072,16"] = dict(entry, late_release=False, ready_release=False, pdl=True)
    assert _tuning.TuningTable(data).gemm[(12288, 3072, 16)].pdl
    data["gemm"]["12288,3072,16"] = dict(entry, ready_release=True)
    with pytest.raises(ValueError, match=r"GemmConfig.ready_release=True .*no longer supported"):
        _tuning.TuningTable(data)


def test_kernel1_chosen_by_the_layers_that_run_it():
    """``--tune-what quant_layer``: the table's kernel-1 entry and the fastest candidates alone are timed inside the
    layers of their K; the config with the best geometric mean of layer times relative to the entry wins, only by
    at least the margin, and a config not timed on every layer the entry was is not scored."""
    kb = kernels_bench_module()
    e = QuantConfig(block_m=1, chunk=1024, split=False, num_warps=8, mode="fast")
    a, b, c, d = (QuantConfig(block_m=1, chunk=1024, split=False, num_warps=w, mode="fast", butterfly=bf)
                  for w, bf in ((4, False), (16, False), (8, True), (16, True)))
    alone = {e: 6.0, a: 7.0, b: 5.0, c: 5.5, d: 9.0}
    assert kb.quant_layer_shortlist(alone, e, top=2) == [e, b, c, a]  # a: the entry on 4 warps
    # the fastest of each other footprint too (2 tokens on 8 warps: f, not the slower g)
    f, g = (QuantConfig(block_m=2, chunk=1024, split=False, num_warps=8, mode="fast", rank_chunk=rc) for rc in (8, 16))
    assert kb.quant_layer_shortlist(alone | {f: 8.0, g: 8.5}, e, top=2) == [e, b, c, a, f]
    assert kb.quant_layer_shortlist({a: 1.0}, e, top=3) == [e, a]  # the entry even where it was not timed alone
    # b is fastest alone but slower in the wide layer; a wins on the geometric mean (0.9 * 0.95 -> 0.925)
    times = {e: {1024: 10.0, 12288: 20.0}, a: {1024: 9.0, 12288: 19.0}, b: {1024: 8.0, 12288: 26.0},
             c: {1024: 9.0}}
    best, scores = kb.pick_by_layers(times, e)
    assert best == a and c not in scores and scores[e] == pytest.approx(1.0)
    assert scores[a] == pytest.approx((0.9 * 0.95) ** 0.5) and scores[b] == pytest.approx((0.8 * 1.3) ** 0.5)
    assert kb.pick_by_layers(times, e, min_gain=0.1)[0] == e  # 7.5 % faster is inside a 10 % margin: kept
    assert kb.pick_by_layers({}, e) == (e, {})  # nothing timed: the entry stays
    with pytest.raises(SystemExit, match=r"--tune-what: unknown \['qaunt'\]; choose from quant, quant_layer, gemm"):
        kb.main(["--tune", "--tune-what", "qaunt"])


def _kernels_bench_on_cpu(monkeypatch):
    """kernels_bench with its GPU-only pieces stubbed, so that ``tune`` runs the reference path on the CPU."""
    kb = kernels_bench_module()
    monkeypatch.setattr(kb, "DEVICE", "cpu")
    monkeypatch.setattr(kb, "cold_copies", lambda nbytes: 1)
    monkeypatch.setattr(kb.torch.cuda, "empty_cache", lambda: None)
    return kb


def _time_by_gemm_config(monkeypatch, kb, us_of):
    """Every timing of ``kb.tune`` runs its call once and returns ``us_of(the kernel-2 config that ran)``."""
    ran = []
    quantized = kb.Layer.quantized

    def recording(self, x, i, quant_config=None, gemm_config=None):
        ran.append(gemm_config)
        return quantized(self, x, i, quant_config, gemm_config)

    def timer(fn, n_copies, **kw):
        fn(0)
        return us_of(ran[-1])

    monkeypatch.setattr(kb.Layer, "quantized", recording)
    monkeypatch.setattr(kb, "graph_time_us", timer)


def test_quant_layer_search_runs_every_shortlisted_config_in_every_layer_of_its_k(monkeypatch):
    """The ``quant_layer`` branch of ``tune`` end to end on the CPU (the reference path, a stub timer that runs each
    call once): every shortlisted kernel-1 config is timed in both layers of K = 1024 in two rounds, the scores are
    logged, and the chosen entry is written for that K and M bucket."""
    import time

    kb = _kernels_bench_on_cpu(monkeypatch)
    ran = []

    def timer(fn, n, **kw):  # runs the call once (the reference path); times that differ from call to call
        fn(0)
        ran.append(fn)
        return 1.0 + 0.01 * (len(ran) % 7)

    monkeypatch.setattr(kb, "graph_time_us", timer)
    table, rows = kb.tune([(1024, 256), (1024, 512)], [16], time.time() + 600, TuningTable(), ("quant_layer",))
    layer_rows = [r for r in rows if r["kernel"] == "1-in-layer"]
    scores = [r for r in rows if r["kernel"] == "1-in-layer-score"]
    assert {r["n"] for r in layer_rows} == {256, 512}
    shortlisted = {r["config"] for r in layer_rows}
    assert len(layer_rows) == 2 * kb.QUANT_LAYER_ROUNDS * len(shortlisted)
    assert {r["config"] for r in scores} == shortlisted and sum(r["entry"] for r in scores) == 1
    chosen = [r["config"] for r in scores if r["chosen"]]
    assert chosen == [str(table.quant[(1024, 1024, 16, True)])]



def _gemm_winner(m, n, k):
    """A small-M kernel-2 candidate with PDL off whose PDL-on twin is not a candidate itself."""
    import dataclasses

    cands = kernels_candidates_module().small_m_candidates(m, n, k)
    return next(c for c in cands if not c.pdl and dataclasses.replace(c, pdl=True) not in cands)


@pytest.mark.parametrize("pdl_gain, want_pdl", [(0.5, True), (-0.5, False)])
def test_kernel2_search_times_its_winner_with_pdl_flipped(monkeypatch, pdl_gain, want_pdl):
    """The ``gemm`` branch of ``tune`` end to end on the CPU (the reference path, a stub timer that reads which
    config ran): the winner is timed once more with ``pdl`` flipped, and the faster of the two is written."""
    import dataclasses
    import time

    kb = _kernels_bench_on_cpu(monkeypatch)
    m, n, k = 16, 256, 1024
    win = _gemm_winner(m, n, k)
    # the winner at 1 µs, with PDL `pdl_gain` µs faster; every other config 5 µs
    _time_by_gemm_config(monkeypatch, kb, lambda cfg: (1.0 if dataclasses.replace(cfg, pdl=False) == win else 5.0)
                         - (pdl_gain if cfg.pdl else 0.0))
    table, rows = kb.tune([(k, n)], [m], time.time() + 600, TuningTable(), ("gemm",))
    assert table.gemm[(n, k, 16)] == dataclasses.replace(win, pdl=want_pdl)
    assert [r["config"] for r in rows if r.get("round") == "pdl"] == [str(dataclasses.replace(win, pdl=True))]


def test_flip_mode_keeps_the_entry_unless_the_variant_is_clearly_faster():
    """flip: / cap: decide by interleaved rounds and a margin: a variant 0.5 % faster leaves the entry, 3 % faster
    replaces it; an entry that failed to run leaves the fastest variant; nothing timed, None."""
    kb = kernels_bench_module()
    entry, tma = GemmConfig(mode="dequant"), GemmConfig(mode="dequant", tma=True)
    assert kb.keep_unless_faster(entry, {entry: 10.0, tma: 9.95}) == (10.0, entry)
    assert kb.keep_unless_faster(entry, {entry: 10.0, tma: 9.7}) == (9.7, tma)
    assert kb.keep_unless_faster(entry, {entry: 10.0}) == (10.0, entry)
    assert kb.keep_unless_faster(entry, {tma: 12.0}) == (12.0, tma)
    assert kb.keep_unless_faster(entry, {}) is None


def test_flip_mode_times_the_entry_and_its_flip_interleaved(monkeypatch):
    """``tune(..., only=("flip:tma",))`` on the CPU with a stub timer: the entry and its TMA twin are timed in turn,
    twice each, and the twin, 3 % faster, is written."""
    import dataclasses
    import time

    kb = _kernels_bench_on_cpu(monkeypatch)
    m, n, k = 16, 256, 1024
    entry = _gemm_winner(m, n, k)
    base = TuningTable()
    base.gemm[(n, k, 16)] = entry
    _time_by_gemm_config(monkeypatch, kb, lambda cfg: 0.97 if cfg.tma else 1.0)
    table, rows = kb.tune([(k, n)], [m], time.time() + 600, base, ("gemm",), only=("flip:tma",))
    assert table.gemm[(n, k, 16)] == dataclasses.replace(entry, tma=True)
    assert [r["config"] for r in rows] == [str(entry), str(dataclasses.replace(entry, tma=True))] * 2


def test_pdl_round_keeps_the_winner_where_the_flip_cannot_win():
    """No PDL in the materialize mode, a flip already timed, a flip past the deadline, a tie: the winner stays."""
    import dataclasses

    kb = kernels_bench_module()
    win = _gemm_winner(16, 256, 1024)
    faster = lambda c: (0.1, c)  # noqa: E731
    mat = (1.0, GemmConfig(mode="materialize"))
    assert kb.pdl_round(mat, [], faster) == mat
    assert kb.pdl_round((1.0, win), [dataclasses.replace(win, pdl=True)], faster) == (1.0, win)
    assert kb.pdl_round((1.0, win), [], lambda c: None) == (1.0, win)
    assert kb.pdl_round((1.0, win), [], lambda c: (1.0, c)) == (1.0, win)
    assert kb.pdl_round((1.0, win), [], faster) == (0.1, dataclasses.replace(win, pdl=True))
