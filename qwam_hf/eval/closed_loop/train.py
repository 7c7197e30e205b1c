"""Flow-matching training of a reference WAM on Meta-World demos (resumable, save_pretrained checkpoints).

The loss is the model's own ``training_loss(batch)`` (video + action flow matching, as upstream: the world
model denoises the frame at the end of the chunk while the action expert denoises the 16-step chunk). The
trainer adds AdamW with warm-up + cosine decay, gradient clipping, an EMA of the weights (the EMA is what
gets evaluated), and checkpoints that a later run -- on this CPU or another machine's GPU -- resumes from:

    <out>/checkpoint-<step>/model/           save_pretrained of the raw weights
    <out>/checkpoint-<step>/ema/             save_pretrained of the EMA weights
    <out>/checkpoint-<step>/optimizer.safetensors + trainer_state.json   (AdamW moments, step, config)
    <out>/final/                             save_pretrained of the EMA weights + closed_loop.json
"""
from __future__ import annotations

import copy
import json
import math
import os
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from qwam_hf.eval.closed_loop.data import DemoDataset
from qwam_hf.eval.closed_loop.tasks import ACTION_DIM, EMBED_DIM, PROPRIO_DIM

POLICY_FILE = "closed_loop.json"  # beside config.json: what the benchmark needs to run the policy


@dataclass
class TrainConfig:
    family: str = "fastwam"
    preset: str = "tiny"
    pretrained: str | None = None  # e.g. "minilm": initialise from all-MiniLM-L6-v2 (see qwam_hf.wams)
    steps: int = 3000
    batch_size: int = 64
    lr: float = 3e-4
    warmup: int = 200
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    ema_decay: float = 0.999
    save_every: int = 500
    log_every: int = 25
    keep_checkpoints: int = 2
    seed: int = 0
    device: str = "cpu"
    dtype: str = "float32"  # "bfloat16" for autocast on GPU
    max_minutes: float | None = None  # stop (and checkpoint) after this much wall time
    model_overrides: dict[str, Any] = field(default_factory=dict)


def build_model(family: str, preset: str, *, pretrained: str | None = None, seed: int | None = None,
                **overrides: Any) -> torch.nn.Module:
    """A reference WAM sized for Meta-World (64x64 RGB, 39-d proprio, 384-d instruction, 16 x 4 actions)."""
    from qwam_hf import wams

    return wams.from_preset(family, preset, shapes="metaworld", pretrained=pretrained, seed=seed, **overrides)


def _progress(step: int, elapsed_s: float, cfg: TrainConfig) -> float:
    """Fraction of the run done: by steps, or by wall time when ``max_minutes`` binds first (so a run cut
    by its time budget still ends its learning-rate decay)."""
    p = step / max(1, cfg.steps)
    if cfg.max_minutes:
        p = max(p, elapsed_s / (60.0 * cfg.max_minutes))
    return min(1.0, p)


def _lr_at(step: int, cfg: TrainConfig, progress: float | None = None) -> float:
    """Linear warm-up over ``warmup`` steps, then cosine decay to 10 % of ``lr`` over the run's progress."""
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    p = (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup) if progress is None else progress
    return cfg.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, p))))


def _save_optimizer(opt: torch.optim.Optimizer, model: torch.nn.Module, path: Path) -> None:
    from safetensors.torch import save_file

    names = {id(p): n for n, p in model.named_parameters()}
    tensors = {}
    for group in opt.param_groups:
        for p in group["params"]:
            st = opt.state.get(p, {})
            for k, v in st.items():
                t = v if isinstance(v, torch.Tensor) else torch.tensor(v)
                tensors[f"{names[id(p)]}::{k}"] = t.detach().cpu().contiguous()
    save_file(tensors, str(path))


def _load_optimizer(opt: torch.optim.Optimizer, model: torch.nn.Module, path: Path) -> None:
    from safetensors.torch import load_file

    tensors = load_file(str(path))
    params = dict(model.named_parameters())
    for key, v in tensors.items():
        name, k = key.rsplit("::", 1)
        if name not in params:
            raise ValueError(f"{path}: optimizer state for unknown parameter {name!r} (model changed?).")
        p = params[name]
        opt.state[p][k] = v.to(p.device) if k != "step" else v
    # AdamW keeps "step" as a float tensor on CPU; others follow the parameter


def _latest_checkpoint(out: Path) -> Path | None:
    cks = sorted(out.glob("checkpoint-*"), key=lambda p: int(p.name.split("-")[1]))
    cks = [c for c in cks if (c / "trainer_state.json").exists()]
    return cks[-1] if cks else None


def _write_policy_file(folder: Path, data: DemoDataset, cfg: TrainConfig, step: int, loss: float | None) -> None:
    info = {"benchmark": "metaworld-v3", "camera": data.camera, "image_size": data.image_size,
            "action_dim": ACTION_DIM, "proprio_dim": PROPRIO_DIM, "instruction_dim": EMBED_DIM,
            "action_horizon": data.horizon, "tasks": data.tasks, "train_steps": step, "final_loss": loss,
            "train_config": asdict(cfg)}
    (folder / POLICY_FILE).write_text(json.dumps(info, indent=2))


def _atomic_save(model: torch.nn.Module, folder: Path) -> None:
    tmp = folder.with_name(folder.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    model.save_pretrained(str(tmp), safe_serialization=True)
    if folder.exists():
        shutil.rmtree(folder)
    os.replace(tmp, folder)


def train(data_root: str | os.PathLike, out_dir: str | os.PathLike, config: TrainConfig | None = None, *,
          tasks: list[str] | None = None, log_file: str | os.PathLike | None = None) -> dict[str, Any]:
    """Train (or resume training of) a reference WAM on the demos in ``data_root``; returns a summary."""
    cfg = config or TrainConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    data = DemoDataset(data_root, tasks, horizon=16)
    device = torch.device(cfg.device)
    if device.type == "cuda":  # fp32 runs use the tensor cores (TF32); bf16 autocast is cfg.dtype
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
    torch.manual_seed(cfg.seed)
    model = build_model(cfg.family, cfg.preset, pretrained=cfg.pretrained, seed=cfg.seed,
                        **cfg.model_overrides).to(device)
    ema = copy.deepcopy(model).eval().requires_grad_(False)
    decay, no_decay = [], []
    for n, p in model.named_parameters():
        (no_decay if p.dim() < 2 or "norm" in n or "modulation" in n else decay).append(p)
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                             {"params": no_decay, "weight_decay": 0.0}], lr=cfg.lr, betas=(0.9, 0.99))
    step = 0
    history: list[dict] = []
    ck = _latest_checkpoint(out)
    if ck is not None:
        from safetensors.torch import load_file

        state = json.loads((ck / "trainer_state.json").read_text())
        if state["config"]["family"] != cfg.family or state["config"]["preset"] != cfg.preset:
            raise ValueError(f"{ck} is a {state['config']['family']}/{state['config']['preset']} run; "
                             f"asked for {cfg.family}/{cfg.preset}. Use another output folder.")
        model.load_state_dict(load_file(str(ck / "model" / "diffusion_pytorch_model.safetensors")))
        ema.load_state_dict(load_file(str(ck / "ema" / "diffusion_pytorch_model.safetensors")))
        _load_optimizer(opt, model, ck / "optimizer.safetensors")
        step = int(state["step"])
        history = state.get("history", [])
    n_params = sum(p.numel() for p in model.parameters())
    log = open(log_file, "a") if log_file else None

    def emit(msg: str) -> None:
        print(msg, flush=True)
        if log:
            log.write(msg + "\n")
            log.flush()

    emit(f"[train] {cfg.family}/{cfg.preset} {n_params / 1e6:.2f} M params, {len(data)} samples from "
         f"{len(data.episode_length)} episodes of {len(data.tasks)} tasks; resume at step {step}/{cfg.steps}")
    amp = cfg.dtype == "bfloat16"
    t0 = time.perf_counter()
    start_step = step
    prior_s = float(history[-1]["elapsed_s"]) if history else 0.0  # wall time of earlier (resumed) runs
    run_loss = []

    def checkpoint(final: bool = False) -> None:
        folder = out / f"checkpoint-{step}"
        folder.mkdir(parents=True, exist_ok=True)
        _atomic_save(model, folder / "model")
        _atomic_save(ema, folder / "ema")
        _save_optimizer(opt, model, folder / "optimizer.safetensors")
        (folder / "trainer_state.json").write_text(json.dumps({"step": step, "config": asdict(cfg), "history": history}))
        for old in sorted(out.glob("checkpoint-*"), key=lambda p: int(p.name.split("-")[1]))[:-cfg.keep_checkpoints]:
            shutil.rmtree(old, ignore_errors=True)

    model.train()
    ema_params, model_params = list(ema.parameters()), list(model.parameters())
    stopped_early = False
    while step < cfg.steps:
        rng = np.random.default_rng([cfg.seed, step])  # data order is a function of the step: resumable
        torch.manual_seed(cfg.seed * 1_000_003 + step)
        batch = {k: v.to(device, non_blocking=True) for k, v in data.sample(cfg.batch_size, rng).items()}
        progress = _progress(step, prior_s + time.perf_counter() - t0, cfg)
        lr = _lr_at(step, cfg, progress if cfg.max_minutes else None)
        for g in opt.param_groups:
            g["lr"] = lr
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
            parts = model.training_loss(batch, return_dict=True)
        loss = parts["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()
        with torch.no_grad():
            d = min(cfg.ema_decay, (1 + step) / (10 + step))
            torch._foreach_lerp_(ema_params, model_params, 1 - d)
        step += 1
        # kept on the device: one host sync per log line, not three per step
        run_loss.append(torch.stack([loss.detach(), parts.get("loss_video", loss).detach(),
                                     parts.get("loss_action", loss).detach()]).float())
        if step % cfg.log_every == 0 or step == cfg.steps:
            m = torch.stack(run_loss).mean(0).tolist()
            el = time.perf_counter() - t0
            rate = (step - start_step) / el
            history.append({"step": step, "loss": float(m[0]), "loss_video": float(m[1]), "loss_action": float(m[2]),
                            "elapsed_s": prior_s + el, "lr": lr})
            emit(f"[train] step {step}/{cfg.steps} loss {m[0]:.4f} (video {m[1]:.4f}, action {m[2]:.4f}) "
                 f"lr {lr:.2e} {rate:.2f} it/s {(prior_s + el) / 60:.1f} min")
            run_loss = []
        if step % cfg.save_every == 0 and step < cfg.steps:
            checkpoint()
        if cfg.max_minutes is not None and (prior_s + time.perf_counter() - t0) > 60 * cfg.max_minutes:
            stopped_early = True
            emit(f"[train] time budget of {cfg.max_minutes} min reached at step {step}; checkpointing")
            break
    checkpoint()
    final = out / "final"
    _atomic_save(ema, final)
    last = history[-1]["loss"] if history else None
    _write_policy_file(final, data, cfg, step, last)
    wall = time.perf_counter() - t0
    emit(f"[train] done: step {step}, {wall / 60:.1f} min this run, final EMA model in {final}")
    if log:
        log.close()
    return {"final": str(final), "step": step, "seconds": wall, "history": history, "stopped_early": stopped_early,
            "num_params": n_params}
