"""The kernels' sm_90 machine code, compiled ahead of time on any machine (no GPU): registers, spills, shared memory
and the instruction mix for each launch config given.

Triton compiles the dequant-mode kernel (``w4a4_dq_gemm_kernel``) for ``GPUTarget("cuda", 90, 32)`` with the
argument specialisation of a real launch (16-byte aligned pointers, strides and sizes divisible by 16), and the
``nvdisasm`` / ``cuobjdump`` shipped in Triton's wheel read the cubin. Spills are the STACK bytes of
``cuobjdump -res-usage`` (ptxas puts spilled registers there; LOCAL stays 0) with the STL / LDL that move them. The main loop is the longest backward
branch. ``instr/code`` = loop instructions × threads / weight codes per iteration: what each 4-bit weight costs
in issue slots, the number to compare between configs (the kernel is memory-bound only while it stays low).
``programs/SM``: how many programs fit on one SM at once from their registers, shared memory and warps (sm_90
occupancy rules), and which of those limits it. At M = 64 the 64-token tiles fit one (135 KB of shared memory for
the x̂ stages, and 202 registers at 8 warps: either alone), the 32-token tiles that replaced them three (H100,
docs/kernels_design.md).
``wgmma operand hazards``: writes to a register that an issued ``wgmma`` still reads, before the wait that retires
it (:func:`mma_operand_hazards`); every shipped config must have none (docs/kernels_design.md, "The wait at the end
of each K step").

``--kernel quant``: kernel 1's main launch (``quant_fast_kernel``, fast mode, Hadamard block 1024, smoothing, a
rank-32 branch with deflation) with the shipped ``QuantConfig`` of ``--shape K,M``. Its loops are unrolled, so the
whole kernel is counted: at one token per program every instruction is on the program's critical path.

``--kernel tile``: kernel 1's many-token launch (``quant_tile_kernel``, ``QuantConfig.transposed``: 16 or 8 tokens x
one Hadamard block of 1024 per program, smoothing, a rank-32 branch with deflation) at ``--shape K,M``; ``--config``
takes ``block_m``, ``num_warps`` and ``max_registers``. Whole-kernel counts with programs per SM
(docs/kernels_design.md, "Why kernel 1 is slow at many tokens").

    python benchmarks/kernels_sass.py                      # the shipped 3072x12288 M=16 config
    python benchmarks/kernels_sass.py --config "num_warps=2,kperm=0" --config "blocks_per_iter=4"
    python benchmarks/kernels_sass.py --kernel quant --shape 1024,16 --config "" --config "rank_chunk=32"
    python benchmarks/kernels_sass.py --kernel tile --shape 3072,8192 --config "" --config "block_m=16,num_warps=8"
    python benchmarks/kernels_sass.py --table --config "tma=1"  # every dequant entry of the table, and with TMA
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import re
import subprocess
import sys
import tempfile
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
KEY_OPS = ("HGMMA", "HMMA", "BAR", "MEMBAR", "LDGSTS", "UTMALDG", "LDS", "LDSM", "STS", "STSM", "LOP3", "PRMT", "HMUL2",
           "FMUL", "F2FP")
QUANT_OPS = ("BAR", "SHFL", "LDS", "STS", "LDSM", "LDG", "STG", "FADD", "FFMA", "FMUL", "HMMA", "HGMMA", "MUFU", "FRND", "PRMT",
             "LOP3", "IMAD")
QUANT_FIELDS = ("block_m", "num_warps", "rank_chunk", "butterfly", "p_splits", "v_before_wait")


def gemm_fields(cfg) -> dict:
    """A dequant-mode ``GemmConfig`` as this tool's config dict (every field but the mode)."""
    return {f: v for f, v in dataclasses.asdict(cfg).items() if f != "mode"}


def quant_fields(cfg) -> dict:
    """A fast-mode ``QuantConfig`` as the config dict of ``--kernel quant``."""
    return {f: v for f, v in dataclasses.asdict(cfg).items() if f in QUANT_FIELDS}


def tile_fields(cfg) -> dict:
    """A transposed ``QuantConfig`` as the config dict of ``--kernel tile`` (no register cap)."""
    return {"block_m": cfg.block_m, "num_warps": cfg.num_warps, "max_registers": 0}


def _kernels():
    sys.path.insert(0, str(ROOT))
    from qwam_hf import _kernels as K  # noqa: E402 - after the path

    return K


def parse_config(text: str, base: dict) -> dict:
    """``"num_warps=2,kperm=0"`` over ``base`` (the GemmConfig fields; ints, 0/1 for flags)."""
    cfg = dict(base)
    for item in filter(None, (t.strip() for t in text.split(","))):
        key, _, val = item.partition("=")
        if key not in cfg:
            raise SystemExit(f"--config {text!r}: unknown field {key!r} (one of {', '.join(cfg)})")
        cfg[key] = bool(int(val)) if isinstance(cfg[key], bool) else int(val)
    return cfg


def gemm_grid(cfg: dict, shape: tuple[int, int, int]):
    """(validated GemmConfig, output tiles, K splits, packed blocks per split) of one dequant-mode launch config at
    ``shape`` = (K, N, M), split as the launch helper ``_gemm._k_split`` splits K."""
    from qwam_hf._kernels import _gemm, _runtime
    from qwam_hf._kernels._tuning import GemmConfig

    k, n, m = shape
    gc = GemmConfig(**cfg, mode="dequant").validate()
    tiles = math.ceil(n / gc.block_n) * math.ceil(m / gc.block_m)
    split, bps = _gemm._k_split(_runtime._packed_width(k) // 32, gc, tiles)
    return gc, tiles, split, bps


def compile_gemm(cfg: dict, shape: tuple[int, int, int], rank: int = 32):
    """The compiled kernel (Triton CompiledKernel) of one dequant-mode launch config at ``shape`` = (K, N, M), for
    sm_90, with the constexprs the launch helper would pass (K split, exponent pre-pass width, padded rank)."""
    import triton
    from triton.backends.compiler import GPUTarget
    from triton.compiler import ASTSource

    from qwam_hf._kernels import _gemm, _runtime
    from qwam_hf._kernels import _triton as tk

    gc, _, split, bps = gemm_grid(cfg, shape)
    k, n, _ = shape
    fn = tk.w4a4_dq_gemm_kernel
    types = dict(xq_ptr="*fp16" if gc.act_prepass else "*u8", xs_ptr="*fp32", wq_ptr="*u8", ws_ptr="*fp16", p_ptr="*fp32", up_ptr="*fp16",
                 bias_ptr="*fp16", out_ptr="*fp16", part_ptr="*fp32", cnt_ptr="*i32")
    consts = dict(BN=gc.block_n, BM=gc.block_m, NB=gc.blocks_per_iter, IS_SPLIT=split > 1, RP=_runtime._rank_pad(rank),
                  HAS_P=True, HAS_BIAS=True, USE_ASM=True, KPERM=gc.kperm, PDL=gc.pdl,
                  ONLINE_SCALE=gc.online_scale, EARLY=gc.block_m <= 64, GP=_gemm._prepass_width(bps, gc),
                  ACT_PREPASS=gc.act_prepass, PEEL=_gemm._peel(bps, gc),
                  EVEN=_gemm._even(n, math.ceil(k / 32), _runtime._packed_width(k) // 32, split, bps, gc),
                  SPLIT_SUM=not (split > 1 and gc.reduce_launch), TRIGGER=split > 1 and gc.reduce_launch and gc.pdl,
                  TMA=gc.tma)
    if gc.tma:  # the weight bytes through a TMA descriptor, [N, blocks, 32] in [BN, NB, 32] boxes
        types["w_desc"] = f"tensordesc<u8[{gc.block_n}, {gc.blocks_per_iter}, 32]>"
    src = ASTSource(fn, *_signature(fn, consts, types))
    options = dict(num_warps=cfg["num_warps"], num_stages=cfg["num_stages"])
    if cfg.get("max_registers"):
        options["maxnreg"] = cfg["max_registers"]
    return triton.compile(src, target=GPUTarget("cuda", 90, 32), options=options)


def _signature(fn, consts: dict, types: dict, unaligned=()) -> tuple[dict, dict, dict]:
    """Triton's (signature, constexprs, attrs) for ``fn``: constexprs from ``consts`` (a constexpr switch not given
    keeps its default, as in a launch that does not pass it), pointer / scalar types from ``types`` (default i32),
    every other argument specialised as 16-divisible like a real aligned launch."""
    signature, constexprs, attrs = {}, {}, {}
    for i, name in enumerate(fn.arg_names):
        param = fn.params[i]
        if name == "ts_ptr" or (name == "w_desc" and name not in types):  # (kernels_timeline.py's timestamps; the
            # TMA descriptor where the config has none: None, compiled out, as in every other launch)
            signature[name] = "constexpr"
            constexprs[(i,)] = None
        elif name not in consts and param.is_constexpr and param.has_default:  # a switch left at its default
            signature[name] = "constexpr"
            constexprs[(i,)] = param.default
        elif name in consts:
            signature[name] = "constexpr"
            constexprs[(i,)] = consts[name]
        else:
            signature[name] = types.get(name, "i32")
            if name not in unaligned:
                attrs[(i,)] = [["tt.divisibility", 16]]
    return signature, constexprs, attrs


def compile_quant(cfg: dict, shape: tuple[int, int], rank: int = 32, block: int = 1024):
    """Kernel 1's main launch (``quant_fast_kernel``) at ``shape`` = (K, M) with the constexprs ``_quant`` passes for
    a fast-mode ``QuantConfig`` (``cfg``): one launch computing ``p`` itself when K is one Hadamard block, else
    ``p`` summed from the first launch's partials. x is contiguous: its channel stride is the constant 1, as Triton
    specialises an integer argument equal to 1 in a real launch (without it the loads along K are not vectorised)."""
    import triton
    from triton.backends.compiler import GPUTarget
    from triton.compiler import ASTSource

    from qwam_hf._kernels import _quant, _runtime
    from qwam_hf._kernels import _triton as tk

    k, m = shape
    rp = _runtime._rank_pad(rank)
    self_p = math.ceil(k / block) == 1  # the split (barrier) variant is not the default at any shipped shape
    nca = 1 if self_p else _quant.p_partial_split(m, k, cfg["p_splits"])[2]
    bm = cfg["block_m"]
    consts = dict(BM=bm, CH=block, A=32, C=32, RP=rp, RC=min(cfg["rank_chunk"], rp), HAS_SMOOTH=True, HAS_P=True,
                  DEFLATE=True, USE_LIBDEVICE=True, SELF_P=self_p, NCAP=_quant._partials_tile(nca, bm, rp),
                  BARRIER=False, PDL=False, LOG_HB=block.bit_length() - 1 if cfg["butterfly"] else 0, RCP=False,
                  EMIT=False, E_FROM_NORM=False, KPERM=True, stride_xk=1,
                  V_EARLY=bool(cfg.get("v_before_wait")) and not self_p)
    types = dict(x_ptr="*fp16", smooth_ptr="*fp32", vt_ptr="*fp16", pbuf_ptr="*fp32", out_ptr="*u8",
                 scale_ptr="*fp32", p_ptr="*fp32", cnt_ptr="*i32", hscale="fp32")
    fn = tk.quant_fast_kernel
    src = ASTSource(fn, *_signature(fn, consts, types, unaligned=("hscale",)))
    warps = max(cfg["num_warps"], 8) if self_p else cfg["num_warps"]
    return triton.compile(src, target=GPUTarget("cuda", 90, 32), options=dict(num_warps=warps))


def compile_tile(cfg: dict, shape: tuple[int, int], rank: int = 32, block: int = 1024):
    """Kernel 1's many-token launch (``quant_tile_kernel``) at ``shape`` = (K, M) with the constexprs ``_quant`` passes
    (``p`` summed from the first launch's partials, reciprocal multiplies with the smoothing reciprocals cached on the
    host; x contiguous, as in :func:`compile_quant`)."""
    import triton
    from triton.backends.compiler import GPUTarget
    from triton.compiler import ASTSource

    from qwam_hf._kernels import _quant, _runtime
    from qwam_hf._kernels import _triton as tk

    k, m = shape
    rp = _runtime._rank_pad(rank)
    nca = _quant.p_partial_split(m, k, 0)[2]
    bm = cfg["block_m"]
    consts = dict(BM=bm, A=block // 32, RP=rp, HAS_SMOOTH=True, HAS_P=True, DEFLATE=True, USE_LIBDEVICE=True,
                  NCAP=_quant._partials_tile(nca, bm, rp), RCP=True, SMOOTH_RECIP=True, stride_xk=1)
    types = dict(x_ptr="*bf16", smooth_ptr="*fp32", vt_ptr="*fp16", pbuf_ptr="*fp32", out_ptr="*u8",
                 scale_ptr="*fp32", p_ptr="*fp32", hscale="fp32")
    fn = tk.quant_tile_kernel
    src = ASTSource(fn, *_signature(fn, consts, types, unaligned=("hscale",)))
    opts = dict(num_warps=cfg["num_warps"], **({"maxnreg": cfg["max_registers"]} if cfg["max_registers"] else {}))
    return triton.compile(src, target=GPUTarget("cuda", 90, 32), options=opts)


def _main_tile(args, K) -> list[dict]:
    k, m = (int(v) for v in args.shape.split(","))
    base = K.default_table().quant_config(m, k, 1024, True, 132)
    if not base.transposed:
        raise SystemExit(f"--kernel tile --shape {args.shape}: the shipped config there is not the many-token tile "
                         f"kernel ({base}); pick M >= {K._tuning.TILE_FROM_M}")
    out = []
    for text in args.config or [""]:
        cfg = parse_config(text, tile_fields(base))
        kernel = compile_tile(cfg, (k, m))
        rep = quant_report(kernel)
        rep["programs_per_sm"], rep["occupancy_limit"] = programs_per_sm(rep["regs"], rep["shared_bytes"],
                                                                         cfg["num_warps"])
        rep["config"] = cfg
        out.append(rep)
        cap = f" maxnreg={cfg['max_registers']}" if cfg["max_registers"] else ""
        print(f"tile bm={cfg['block_m']} w={cfg['num_warps']}{cap}: regs {rep['regs']}, {_spill_text(rep)}, smem "
              f"{rep['shared_bytes']} ({rep['programs_per_sm']} programs/SM, {rep['occupancy_limit']}), "
              f"{rep['instructions']} instr " + " ".join(f"{o}={v}" for o, v in rep["ops"].items() if v))
    return out


def _tool(name: str) -> str:
    import triton

    return os.path.join(os.path.dirname(triton.__file__), "backends", "nvidia", "bin", name)


def _disassemble(kernel) -> tuple[list[str], dict]:
    """The SASS instruction lines of ``kernel`` and its resources per thread: ``regs``, ``stack_bytes`` (where ptxas
    puts register spills: ``cuobjdump`` reports them as STACK, not LOCAL) and ``local_bytes`` (other local memory)."""
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "k.cubin")
        Path(path).write_bytes(kernel.asm["cubin"])
        sass = subprocess.run([_tool("nvdisasm"), "-c", path], capture_output=True, text=True, check=True).stdout
        res = subprocess.run([_tool("cuobjdump"), "-res-usage", path], capture_output=True, text=True).stdout
    found = {key: re.search(rf"{key}:(\d+)", res) for key in ("REG", "STACK", "LOCAL")}
    val = {key: int(m.group(1)) if m else None for key, m in found.items()}
    return sass.splitlines(), dict(regs=val["REG"], stack_bytes=val["STACK"], local_bytes=val["LOCAL"])


def _spills(lines: list[str], res: dict) -> dict:
    """``res`` plus the spill traffic in the code: STL / LDL instructions (local stores / loads)."""
    ops = _op_counts([x for x in lines if _is_instr(x)], ("STL", "LDL"))
    return dict(res, spill_stores=ops["STL"], spill_loads=ops["LDL"])


def _spill_text(rep: dict) -> str:
    return (f"spills {rep['stack_bytes']} B ({rep['spill_stores']} STL / {rep['spill_loads']} LDL)"
            + (f", local {rep['local_bytes']} B" if rep["local_bytes"] else ""))


def _is_instr(line: str) -> bool:
    return re.search(r"/\*[0-9a-f]{4,}\*/", line) is not None


def _op_counts(lines: list[str], keys: tuple[str, ...]) -> dict:
    ops = Counter(re.search(r"\*/\s+(?:@!?U?P\w+\s+)?([A-Z0-9_]+)", x).group(1) for x in lines)
    return {k: ops.get(k, 0) for k in keys}


# Instructions that write no general register (or whose first operand is not a destination): stores, barriers,
# branches, fences, uniform-datapath ops (UR registers), predicate-only results, asynchronous copies.
_NO_REG_DEST = ("ST", "BAR", "BRA", "EXIT", "RET", "LDGDEPBAR", "DEPBAR", "WARPGROUP", "FENCE", "MEMBAR", "NOP", "RED",
                "CCTL", "ISETP", "FSETP", "HSETP", "DSETP", "PLOP3", "U", "R2UR", "LDGSTS", "SYNCS", "WARPSYNC",
                "ERRBAR", "CALL", "BSSY", "BSYNC", "YIELD", "ACQBULK", "ARRIVES")
_SASS_INSTR = re.compile(r"/\*([0-9a-f]{4,})\*/\s+(?:@!?U?P\w+\s+)?([A-Za-z0-9_.]+)\s*(.*?)\s*;")


def _regs(operand: str, width: int) -> list[int]:
    m = re.match(r"-?\|?R(\d+)", operand)
    return list(range(int(m.group(1)), int(m.group(1)) + width)) if m else []


def _dest_width(op: str) -> int:
    if op.startswith("LDSM"):
        return {"4": 4, "2": 2}.get(op.rsplit(".", 1)[-1], 1)
    if ".128" in op:
        return 4
    return 2 if (".64" in op or ".WIDE" in op or op.startswith("CS2R")) else 1


def _loops(lines: list[str]) -> list[tuple[int, int]]:
    """The loops of ``nvdisasm`` output: (label line, branch line) of every predicated branch back to an earlier
    label. An unconditional branch back is not a loop: ptxas places the retry loops of the TMA barrier waits after
    the kernel's end, each returning to its wait with a plain ``BRA``."""
    labels, loops = {}, []
    for j, line in enumerate(lines):
        lab = re.match(r"\s*(\.L_x_\d+):", line)
        if lab:
            labels[lab.group(1)] = j
        b = re.search(r"@!?U?P\w+\s+BRA `\((\.L_x_\d+)\)", line)
        if b and b.group(1) in labels:
            loops.append((labels[b.group(1)], j))
    return loops


def mma_operand_hazards(lines: list[str]) -> list[str]:
    """Writes to a register that an issued, not yet waited-for ``wgmma`` (SASS ``HGMMA``) still reads: its A operand
    (register-A form, 4 registers) or its accumulator, before the ``WARPGROUP.DEPBAR`` that retires its group. PTX
    leaves such a write undefined (``wgmma.wait_group``: "accessing the accumulator register or the input registers
    containing the fragments of matrix A ... without first performing a wgmma.wait_group ... is undefined behavior");
    on an H100 / H200 it corrupts the operand when the tensor core reads it late, rows of one warp at a time, on a
    different tile each launch. Triton 3.6 emits it when a loop leaves the K step's last dot in flight across the back
    edge (triton-lang/triton#9433): the next step's dequantize rewrites that dot's A registers. Scans the code in
    order and every loop (backward branch) twice, so that a group left in flight at the end of an iteration meets
    the writes at the top of the next. Returns one line per hazard (addresses as ``nvdisasm`` prints them)."""
    instr = {}  # line index -> (address, opcode, operands)
    for i, line in enumerate(lines):
        m = _SASS_INSTR.search(line)
        if m:
            addr, op, args = m.groups()
            instr[i] = (addr, op, [a.strip() for a in args.split(",")] if args else [])
    regions = [sorted(instr)] + [[i for i in range(a, b + 1) if i in instr] * 2 for a, b in _loops(lines)]
    found: dict[tuple, str] = {}
    for region in regions:
        groups: list[dict] = []  # committed groups, oldest first, each {reg: (HGMMA address, role)}
        open_group: dict = {}
        for i in region:
            addr, op, ops = instr[i]
            if op.startswith("WARPGROUP.DEPBAR"):
                n = int(ops[-1], 0) if ops and re.fullmatch(r"0x[0-9a-f]+|\d+", ops[-1]) else 0
                groups = groups[len(groups) - n:] if n else []
                open_group = open_group if n else {}
                continue
            if op.startswith("HGMMA"):
                shape = re.search(r"HGMMA\.\d+x(\d+)x\d+\.(F32|F16|S32)", op)
                acc_w = int(shape.group(1)) // (4 if shape and shape.group(2) == "F16" else 2) if shape else 0
                for r in _regs(ops[0], acc_w):
                    open_group[r] = (addr, "accumulator")
                if len(ops) > 1:
                    for r in _regs(ops[1], 4):
                        open_group[r] = (addr, "A operand")
                if "gsb0" in ops:
                    groups.append(open_group)
                    open_group = {}
                continue
            if not ops or op.startswith(_NO_REG_DEST):
                continue
            dest = ops[1] if re.fullmatch(r"U?P(\d|T)", ops[0]) and len(ops) > 1 else ops[0]
            pending = {r: v for g in groups + [open_group] for r, v in g.items()}
            for r in _regs(dest, _dest_width(op)):
                if r in pending:
                    src, role = pending[r]
                    found[(addr, r)] = (f"{addr}: {op} writes R{r}, the {role} of the HGMMA at {src} "
                                        f"before its WARPGROUP.DEPBAR")
    return [found[k] for k in sorted(found)]


# sm_90 per-SM limits (CUDA occupancy rules): 64K registers allocated per warp in 256-register units with the
# per-thread count rounded up to 8, 228 KB of shared memory with 1 KB reserved per program, 64 warps, 32 programs
SM90_REGS, SM90_SMEM, SM90_SMEM_RESERVED, SM90_WARPS, SM90_PROGRAMS = 65536, 233472, 1024, 64, 32


def programs_per_sm(regs: int, shared_bytes: int, num_warps: int) -> tuple[int, str]:
    """How many programs of a kernel fit on one sm_90 SM at once, and which resources limit that ("a and b" on a
    tie)."""
    per_warp = math.ceil(math.ceil(regs / 8) * 8 * 32 / 256) * 256
    limits = {"registers": (SM90_REGS // per_warp) // num_warps if per_warp else SM90_PROGRAMS,
              "shared memory": SM90_SMEM // (shared_bytes + SM90_SMEM_RESERVED),
              "warps": SM90_WARPS // num_warps, "programs": SM90_PROGRAMS}
    n = min(limits.values())
    return n, " and ".join(k for k, v in limits.items() if v == n)


def sass_report(kernel, cfg: dict) -> dict:
    """Registers, spills, shared memory and the main loop's instruction mix of kernel 2."""
    lines, res = _disassemble(kernel)
    loop: list[str] = []
    for start, end in _loops(lines):  # the main loop: the longest backward branch over a tensor-core dot
        body = [x for x in lines[start:end + 1] if _is_instr(x)]
        mma = any(re.search(r"\*/\s+(?:@!?U?P\w+\s+)?U?H(?:G)?MMA", x) for x in body)
        loop = body if mma and len(body) > len(loop) else loop
    codes = cfg["block_n"] * cfg["blocks_per_iter"] * 64  # weight codes per loop iteration
    per_sm, limit = programs_per_sm(res["regs"], kernel.metadata.shared, cfg["num_warps"])
    return dict(_spills(lines, res), shared_bytes=kernel.metadata.shared, programs_per_sm=per_sm,
                occupancy_limit=limit, mma_hazards=mma_operand_hazards(lines),
                instructions=sum(map(_is_instr, lines)), loop_instructions=len(loop),
                instr_per_code=round(len(loop) * 32 * cfg["num_warps"] / codes, 2), loop_ops=_op_counts(loop, KEY_OPS))


def quant_report(kernel) -> dict:
    """Registers, spills, shared memory and the whole instruction mix of kernel 1 (its loops are unrolled)."""
    lines, res = _disassemble(kernel)
    body = [x for x in lines if _is_instr(x)]
    return dict(_spills(lines, res), shared_bytes=kernel.metadata.shared, instructions=len(body),
                num_warps=kernel.metadata.num_warps, ops=_op_counts(body, QUANT_OPS),
                mma_hazards=mma_operand_hazards(lines))


def _main_quant(args, K) -> list[dict]:
    k, m = (int(v) for v in args.shape.split(","))
    base = K.default_table().quant_config(m, k, 1024, True, 132)
    if base.mode != "fast" or base.transposed:
        raise SystemExit(f"--kernel quant --shape {args.shape}: the shipped config there is not the few-token fast "
                         f"kernel ({base}); pick M <= 256")
    base = quant_fields(base)
    out = []
    for text in args.config or [""]:
        cfg = parse_config(text, base)
        rep = quant_report(compile_quant(cfg, (k, m)))
        # the main launch's grid (tokens per program x Hadamard blocks) and how much of an SM one program holds:
        # what it leaves for kernel 2's programs beside it in the layer (--tune-what quant_layer)
        rep["programs_per_sm"], rep["occupancy_limit"] = programs_per_sm(rep["regs"], rep["shared_bytes"],
                                                                         rep["num_warps"])
        rep["programs"] = math.ceil(m / cfg["block_m"]) * math.ceil(k / 1024)
        rep["registers_per_program"] = rep["regs"] * 32 * rep["num_warps"]
        rep["config"] = cfg
        out.append(rep)
        print(f"bm={cfg['block_m']} w={rep['num_warps']} rc={cfg['rank_chunk']} butterfly={int(cfg['butterfly'])}"
              f"{' v_before_wait' if cfg.get('v_before_wait') else ''}: regs {rep['regs']} "
              f"({rep['registers_per_program']} per program, {rep['programs_per_sm']} programs/SM, "
              f"{rep['occupancy_limit']}; grid {rep['programs']}), {_spill_text(rep)}, smem {rep['shared_bytes']}, "
              f"{rep['instructions']} instr " + " ".join(f"{o}={v}" for o, v in rep["ops"].items() if v))
    return out


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kernel", choices=("gemm", "quant", "tile"), default="gemm",
                    help="kernel 2 (gemm), kernel 1 at few tokens (quant) or at many (tile)")
    ap.add_argument("--shape", default=None,
                    help="K,N,M (gemm; default 3072,12288,16) or K,M (quant: default 1024,16; tile: 3072,8192) whose "
                         "shipped config is the base")
    ap.add_argument("--config", action="append", default=[],
                    help="GemmConfig fields over the base, e.g. 'num_warps=2,kperm=0' (repeatable; none: the base)")
    ap.add_argument("--table", action="store_true",
                    help="gemm: every dequant-mode entry up to 1024 tokens of the tuning table in use "
                         "(QWAM_KERNEL_TUNING overrides the shipped one) at its bucket's M (at most 1000), as it is "
                         "and with each --config over it, instead of one --shape")
    ap.add_argument("--json", default=None, help="also write the reports here")
    args = ap.parse_args(argv)
    K = _kernels()
    if args.kernel in ("quant", "tile"):
        args.shape = args.shape or ("1024,16" if args.kernel == "quant" else "3072,8192")
        out = (_main_quant if args.kernel == "quant" else _main_tile)(args, K)
        if args.json:
            Path(args.json).write_text(json.dumps(out, indent=1))
        return out
    if args.table:  # every dequant-mode entry of the table in use, as shipped and with each --config over it
        out = []
        table = K.default_table()
        for (n, k, mb), entry in sorted(table.gemm.items()):
            if entry.mode == "dequant" and mb <= 1024:
                for text in [""] + args.config:
                    out.append(_gemm_report(parse_config(text, gemm_fields(entry)), (k, n, min(mb, 1000)),
                                            f"{k}x{n} M={mb}{' ' + text if text else ''}: "))
    else:
        args.shape = args.shape or "3072,12288,16"
        k, n, m = (int(v) for v in args.shape.split(","))
        base = K.default_table().gemm_config(m, n, k, 132)  # the H100's shipped table (heuristic where it has none)
        if base.mode != "dequant":
            base = K._tuning.heuristic_gemm_config(m, n, k, 132)
        out = [_gemm_report(parse_config(text, gemm_fields(base)), (k, n, m)) for text in args.config or [""]]
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return out


def _gemm_report(cfg: dict, shape: tuple[int, int, int], prefix: str = "") -> dict:
    """:func:`sass_report` of one kernel-2 config at ``shape`` = (K, N, M), with its grid and waves, printed."""
    k, n, m = shape
    rep = sass_report(compile_gemm(cfg, shape), cfg)
    _, tiles, split, _ = gemm_grid(cfg, shape)
    rep.update(shape=[k, n, m], programs=tiles * split, waves=round(tiles * split / (rep["programs_per_sm"] * 132), 2))
    rep["config"] = {f: cfg[f] for f in ("block_n", "block_m", "blocks_per_iter", "num_warps", "num_stages",
                                          "kperm", "online_scale", "max_registers", "act_prepass",
                                          "reduce_launch", "tma")}
    c = rep["config"]
    cap = ((f" maxnreg={c['max_registers']}" if c["max_registers"] else "")
           + "".join(f" {f}" for f in ("act_prepass", "online_scale", "reduce_launch", "tma") if c[f]))
    print(f"{prefix}bn={c['block_n']} bm={c['block_m']} nb={c['blocks_per_iter']} w={c['num_warps']} "
          f"st={c['num_stages']} kperm={int(c['kperm'])}{cap}: regs {rep['regs']}, {_spill_text(rep)}, smem "
          f"{rep['shared_bytes']} ({rep['programs_per_sm']} programs/SM, {rep['occupancy_limit']}; grid "
          f"{rep['programs']} = {rep['waves']} waves on 132 SMs), loop "
          f"{rep['loop_instructions']} instr ({rep['instr_per_code']} per code), "
          f"{len(rep['mma_hazards'])} wgmma operand hazards "
          + " ".join(f"{o}={v}" for o, v in rep["loop_ops"].items() if v))
    return rep


if __name__ == "__main__":
    main()
