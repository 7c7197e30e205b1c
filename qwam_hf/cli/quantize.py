"""Quantize a WAM with Q-WAM (or a baseline) and save it as a Hugging Face checkpoint (save_pretrained).

The result loads back with the model class's own from_pretrained after `import qwam_hf`:
    import qwam_hf; from qwam_hf.wams import FastWAM; model = FastWAM.from_pretrained("fastwam-qwam-w4a4")

Examples:
  qwam calibrate --model ./fastwam-bf16 --samples calib.safetensors --out aog.safetensors
  qwam quantize --model ./fastwam-bf16 --calibration aog.safetensors --out ./fastwam-qwam-w4a4
  qwam quantize --model fastwam:tiny --samples synthetic:8 --out /tmp/tiny-qwam     # calibrates first
  qwam quantize --model ./fastwam-bf16 --method rtn --out ./fastwam-rtn             # data-free baseline
  qwam quantize --model mypkg.robot:build_wam --calibration aog.safetensors --out ./mine-qwam
  qwam quantize --model ./fastwam-bf16 --calibration aog.safetensors --keep-slower-than-bf16 --out ./fastwam-mix

Methods: qwam (default; smoothing + Hadamard + the AOG action-subspace branch, Eq. 2-10), rtn, smoothquant,
smooth_rotate, vidit_q, svdquant. All but rtn and smooth_rotate need calibration statistics: pass
--calibration (from `qwam calibrate`) or --samples to calibrate here.
"""
from __future__ import annotations

import argparse
import os
import warnings


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", required=True,
                   help="float WAM: family:preset (fastwam:tiny), a save_pretrained folder, or pkg.module:factory")
    p.add_argument("--out", required=True, help="output folder (written atomically; must not exist unless --overwrite)")
    p.add_argument("--method", default="qwam",
                   help="qwam (default), rtn, smoothquant, smooth_rotate, vidit_q or svdquant")
    p.add_argument("--calibration", default=None, help="AOG statistics file written by `qwam calibrate`")
    p.add_argument("--samples", default=None,
                   help="calibrate here on these samples (.safetensors / .pt / synthetic:N) when --calibration is not given")
    p.add_argument("--num-probes", type=int, default=12, help="probes per sample when calibrating here (default 12)")
    p.add_argument("--batch-size", type=int, default=1, help="rows per sample when splitting --samples (default 1)")
    p.add_argument("--rank", type=int, default=32, help="rank r of the action-subspace / SVD branch (default 32)")
    p.add_argument("--group-size", type=int, default=32, help="channels per 4-bit scale (default 32)")
    p.add_argument("--alpha", type=float, default=0.5, help="SmoothQuant migration strength (default 0.5)")
    p.add_argument("--skip", nargs="*", default=None, metavar="PATTERN",
                   help="module names / fnmatch patterns kept in 16 bit (modules_to_not_convert)")
    p.add_argument("--keep-slower-than-bf16", action="store_true",
                   help="also keep in 16 bit every layer the speed table says runs slower W4A4 than bf16 at the rows "
                        "one denoising step gives it (traced; the speed table of --card, else $QWAM_SPEED_TABLE, "
                        "else the shipped table of this machine's GPU, else the H100's)")
    p.add_argument("--speed-table", default=None,
                   help="with --keep-slower-than-bf16: judge with this speed table (e.g. one `qwam bench --speed-table` "
                        "wrote on your robot's GPU) instead of a shipped one")
    p.add_argument("--card", default=None,
                   help="with --keep-slower-than-bf16: the card the model will run on, whose shipped speed table "
                        "judges the layers (h100, h200); default this machine's GPU, else h100")
    p.add_argument("--tokens", type=int, default=None,
                   help="with --keep-slower-than-bf16: judge every layer at this M (rows per call) instead of the "
                        "traced rows (for a WAM without encode_conditioning / action_velocity)")
    p.add_argument("--asp-experts", default="auto",
                   help="experts that get the action-subspace branch: auto (by action mass, Eq. 10) or a "
                        "comma-separated list of expert names")
    p.add_argument("--seed", type=int, default=0, help="seed of random preset weights and of the probes")
    p.add_argument("--max-shard-size", default=None, help="e.g. 2GB (default: the library's)")
    p.add_argument("--overwrite", action="store_true", help="write into --out even if it exists (its old weight files are replaced)")


def _keep_slower_layers(model, config, tokens, log, card=None, speed_table=None):
    """``config`` with the layers ``layers_slower_than_bf16`` lists added to ``modules_to_not_convert``: at ``tokens``
    rows, or at each layer's rows in one traced denoising step (``action_step_rows``)."""
    from qwam_hf.convert import select_targets
    from qwam_hf.plan import action_step_rows, layers_slower_than_bf16, load_speed_table

    table = load_speed_table(speed_table, card=card)
    if tokens is None:
        try:
            tokens = action_step_rows(model, config)
        except TypeError as e:
            raise TypeError(f"--keep-slower-than-bf16 traces one denoising step, which needs the reference WAM "
                            f"inference contract: {e}; pass --tokens M to judge every layer at M rows") from None
    keep = layers_slower_than_bf16(model, config, tokens=tokens, speed_table=table)
    targets = select_targets(model, config)
    where = "at M = %d" % tokens if isinstance(tokens, int) else "at the rows of one traced denoising step"
    log(f"--keep-slower-than-bf16: {len(keep)} of {len(targets)} target layers are slower W4A4 than bf16 {where} "
        f"(speed table {table['path']}); they stay 16-bit")
    if len(keep) == len(targets):
        raise ValueError(f"--keep-slower-than-bf16: every one of the {len(targets)} target layers is slower W4A4 than "
                         f"bf16 {where} according to {table['path']}, so nothing would be quantized; drop the option "
                         "to quantize for memory anyway, or measure your card (`qwam bench --model ... --speed-table FILE` on "
                         "it) and pass --speed-table FILE")
    config.modules_to_not_convert = list(config.modules_to_not_convert or []) + keep
    config.post_init()  # validated as the constructor validates it
    return config


def run(args: argparse.Namespace) -> int:
    from qwam_hf import QWAMConfig, calibrate, quantize_model
    from qwam_hf.cli import _common as C
    from qwam_hf.eval.fidelity import block_footprint

    if os.path.exists(args.out) and not args.overwrite:
        raise FileExistsError(f"--out {args.out!r} exists; choose another folder or pass --overwrite")
    if os.path.isfile(args.out):
        raise FileExistsError(f"--out {args.out!r} is a file; pass a folder")
    if args.calibration and not os.path.isfile(args.calibration):
        raise FileNotFoundError(f"--calibration {args.calibration!r}: no such file (write it with `qwam calibrate`)")
    asp = args.asp_experts if args.asp_experts == "auto" else [e.strip() for e in args.asp_experts.split(",") if e.strip()]
    config = QWAMConfig(method=args.method, rank=args.rank, group_size=args.group_size, alpha=args.alpha,
                        modules_to_not_convert=args.skip, asp_experts=asp)
    model, desc = C.load_wam(args.model, seed=args.seed)
    adapter = C.require_adapter(model, f"--model {args.model}")
    for flag, value in (("--tokens", args.tokens), ("--card", args.card), ("--speed-table", args.speed_table)):
        if value is not None and not args.keep_slower_than_bf16:
            raise ValueError(f"{flag} only applies with --keep-slower-than-bf16")
    if args.card is not None and args.speed_table is not None:
        raise ValueError("pass --card (a shipped table) or --speed-table (your own), not both")
    if args.keep_slower_than_bf16:
        config = _keep_slower_layers(model, config, args.tokens, C.log, card=args.card, speed_table=args.speed_table)
    stats = None
    if args.calibration:
        from qwam_hf.calib import AOGStats

        stats = AOGStats.load(args.calibration)
    elif config.needs_stats:
        if not args.samples:
            raise ValueError(f"--method {args.method} needs calibration statistics: pass --calibration aog.safetensors "
                             f"(run `qwam calibrate --model {args.model} --samples ... --out aog.safetensors`) or "
                             "--samples to calibrate here; data-free methods: rtn, smooth_rotate")
        samples = C.load_sample_list(args.samples, model, args.batch_size, args.seed)
        C.log(f"calibrating the AOG on {len(samples)} sample(s) of {args.samples}")
        stats = calibrate(model, None, samples, num_probes=args.num_probes, seed=args.seed, progress=True)
        if args.method == "vidit_q":
            from qwam_hf.plan.baselines import VIDIT_Q_METADATA_KEY, vidit_q_sensitivity

            C.log("vidit_q: per-layer sensitivity analysis")
            stats.metadata[VIDIT_Q_METADATA_KEY] = vidit_q_sensitivity(model, samples, stats, config, seed=args.seed + 1)
    names = list(adapter.resolve(model))
    with warnings.catch_warnings():
        warnings.simplefilter("default")
        quantize_model(model, config, stats)
    kw = {"max_shard_size": args.max_shard_size} if args.max_shard_size else {}
    model.save_pretrained(args.out, **kw)  # written to a temporary folder, then moved into place
    fp = block_footprint(model, [n for n in names if n in dict(model.named_modules())])
    print(f"{desc} -> {args.out}")
    print(f"method {args.method}: {fp['num_quantized']} layers W4A4 ({fp['num_float']} kept 16-bit), "
          f"{fp['bpw']:.2f} bits per weight, quantized blocks {fp['bytes'] / 1e6:.3f} MB "
          f"(bf16 {fp['bf16_bytes'] / 1e6:.3f} MB, {fp['bf16_bytes'] / max(fp['bytes'], 1):.2f}x smaller)")
    print(f"next: qwam inspect {args.out}   |   load: {type(model).__name__}.from_pretrained({args.out!r}) after import qwam_hf")
    return 0
