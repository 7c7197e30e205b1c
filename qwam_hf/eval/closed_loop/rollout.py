"""Closed-loop evaluation of any WAM (float or quantized) on Meta-World v3 with action chunking.

The model only needs the reference-WAM inference contract: ``encode_conditioning(image=, proprio=,
instruction=) -> cache`` and ``generate_actions(cache, noise, num_inference_steps=T) -> (B, h, 4)``. Every
replan draws its initial noise from a generator seeded by (episode seed, replan index), and episodes are
seeded by :func:`~qwam_hf.eval.closed_loop.seeds.episode_seed`, so two methods evaluated with the same
``seed`` see the same layouts, the same appearance randomization and the same sampler noise: their
success differences are paired.
"""
from __future__ import annotations

import io
import time
from dataclasses import dataclass
from typing import Any, Iterable

import numpy as np
import torch

from qwam_hf.eval.closed_loop.seeds import episode_seed
from qwam_hf.eval.closed_loop.stats import wilson_interval
from qwam_hf.eval.closed_loop.tasks import ACTION_DIM, EMBED_DIM, PROPRIO_DIM, resolve_tasks

CONDITIONS = ("clean", "randomized")


@dataclass
class RolloutConfig:
    execute_steps: int = 8  # actions executed from each predicted chunk before replanning
    num_inference_steps: int | None = None  # Euler steps T (None: the model's default)
    max_episode_steps: int = 250
    camera: str = "corner"
    image_size: int = 64
    device: str = "cpu"  # where the workers run the model ("cuda": each worker process puts it on the GPU)
    kernel_preference: str = "auto"  # qwam_hf.ops.dispatch preference in the workers (auto | triton | reference)
    batch_episodes: int = 5  # episodes of one task stepped in lockstep, their replans batched in one model call


def _model_dims(model: Any) -> dict[str, int | None]:
    cfg = getattr(model, "config", None)
    get = (lambda k: getattr(cfg, k, None) if not isinstance(cfg, dict) else cfg.get(k)) if cfg is not None else (lambda k: None)
    return {k: (int(get(k)) if get(k) is not None else None)
            for k in ("action_dim", "action_horizon", "proprio_dim", "instruction_dim", "image_size")}


def check_policy(model: Any, rollout: RolloutConfig) -> dict[str, int | None]:
    """Validate that ``model`` can drive Meta-World before any rollout starts (raise ValueError/TypeError)."""
    for fn in ("encode_conditioning", "generate_actions"):
        if not callable(getattr(model, fn, None)):
            raise TypeError(f"{type(model).__name__} has no {fn}(); closed-loop evaluation needs the WAM inference "
                            "contract encode_conditioning(**obs) -> cache, generate_actions(cache, noise, num_inference_steps).")
    dims = _model_dims(model)
    want = {"action_dim": ACTION_DIM, "proprio_dim": PROPRIO_DIM, "instruction_dim": EMBED_DIM,
            "image_size": rollout.image_size}
    for k, v in want.items():
        if dims[k] is not None and dims[k] != v:
            what = {"action_dim": "Meta-World actions are 4-d (dx, dy, dz, gripper)",
                    "proprio_dim": "Meta-World's goal-observable state is 39-d",
                    "instruction_dim": "task instructions are 384-d embeddings",
                    "image_size": f"the benchmark renders {rollout.image_size}x{rollout.image_size} frames"}[k]
            raise ValueError(f"Model config {k}={dims[k]} does not match the suite ({k}={v}): {what}. "
                             "Train/convert a model for this suite (see docs/benchmark.md).")
    h = dims["action_horizon"]
    if rollout.execute_steps < 1 or (h is not None and rollout.execute_steps > h):
        raise ValueError(f"execute_steps={rollout.execute_steps} must be in [1, action_horizon={h}].")
    if rollout.max_episode_steps < 1 or rollout.max_episode_steps > 500:
        raise ValueError(f"max_episode_steps must be in [1, 500], got {rollout.max_episode_steps}.")
    return dims


def check_rollout_device(rollout: RolloutConfig) -> None:
    """Refuse a bad ``device`` / ``kernel_preference`` before any worker process starts."""
    from qwam_hf.ops.dispatch import PREFERENCES

    if rollout.kernel_preference not in PREFERENCES:
        raise ValueError(f"kernel_preference={rollout.kernel_preference!r} is not one of {PREFERENCES}.")
    try:
        dev = torch.device(rollout.device)
    except (RuntimeError, TypeError) as e:
        raise ValueError(f"device={rollout.device!r} is not a torch device ({e}); use 'cpu' or 'cuda'.") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device={rollout.device!r} but torch sees no CUDA GPU here; evaluate with device='cpu'.")


class ChunkPolicy:
    """Turns a WAM into a per-step policy: predict a chunk, execute ``execute_steps`` actions, replan."""

    def __init__(self, model: Any, rollout: RolloutConfig, horizon: int | None = None) -> None:
        self.model, self.rollout = model, rollout
        self.device = torch.device(rollout.device)
        self.horizon = horizon or _model_dims(model)["action_horizon"] or 16
        p = next(iter(model.parameters()), None) if hasattr(model, "parameters") else None
        self.dtype = p.dtype if p is not None and p.is_floating_point() else torch.float32

    @torch.no_grad()
    def predict_chunks(self, obs: list[dict[str, np.ndarray]], noise_seeds: list[int]) -> np.ndarray:
        """Chunks (B, h, 4) for B observations at once; replan i's noise comes from ``noise_seeds[i]`` alone."""
        img = torch.from_numpy(np.stack([o["image"] for o in obs])).permute(0, 3, 1, 2).float().div_(255.0)
        inputs = {"image": img, "proprio": torch.from_numpy(np.stack([o["proprio"] for o in obs])).float(),
                  "instruction": torch.from_numpy(np.stack([o["instruction"] for o in obs])).float()}
        inputs = {k: v.to(self.device, self.dtype) for k, v in inputs.items()}
        noise = torch.stack([torch.randn((self.horizon, ACTION_DIM), generator=torch.Generator().manual_seed(int(s)))
                             for s in noise_seeds]).to(self.device, self.dtype)
        cache = self.model.encode_conditioning(**inputs)
        kw = {"num_inference_steps": self.rollout.num_inference_steps} if self.rollout.num_inference_steps else {}
        actions = self.model.generate_actions(cache, noise, **kw)
        b = len(obs)
        if tuple(actions.shape) != (b, self.horizon, ACTION_DIM):
            raise ValueError(f"generate_actions returned shape {tuple(actions.shape)}; expected ({b}, {self.horizon}, "
                             f"{ACTION_DIM}) for Meta-World (4-d actions).")
        out = actions.float().cpu().numpy()
        if not np.all(np.isfinite(out)):
            raise ValueError("generate_actions returned non-finite actions (NaN/inf): the model or its quantization is broken.")
        return out

    def predict_chunk(self, obs: dict[str, np.ndarray], noise_seed: int) -> np.ndarray:
        """One chunk (h, 4) for one observation."""
        return self.predict_chunks([obs], [noise_seed])[0]


def run_episodes(envs: list[Any], policy: ChunkPolicy, seeds: list[int],
                 reference: ChunkPolicy | None = None) -> list[dict[str, Any]]:
    """Closed-loop episodes ``seeds[i]`` in ``envs[i]``, stepped in lockstep so that every replan of the
    block is one batched model call. Returns per episode: success, steps, replans and (with ``reference``)
    the action error sums of its replans."""
    n = len(seeds)
    obs = [env.reset(s) for env, s in zip(envs, seeds)]
    queues: list[list[np.ndarray]] = [[] for _ in range(n)]
    done = [False] * n
    info: list[dict[str, Any]] = [{"success": False, "steps": 0} for _ in range(n)]
    replans, err2, ref2 = [0] * n, [0.0] * n, [0.0] * n
    while not all(done):
        need = [i for i in range(n) if not done[i] and not queues[i]]
        if need:
            noise_seeds = [(int(seeds[i]) * 1009 + replans[i]) & 0x7FFFFFFF for i in need]
            chunks = policy.predict_chunks([obs[i] for i in need], noise_seeds)
            refs = reference.predict_chunks([obs[i] for i in need], noise_seeds) if reference is not None else None
            for j, i in enumerate(need):
                if refs is not None:
                    err2[i] += float(((chunks[j] - refs[j]) ** 2).sum())
                    ref2[i] += float((refs[j] ** 2).sum())
                replans[i] += 1
                queues[i] = list(chunks[j][: policy.rollout.execute_steps])
        for i in range(n):
            if not done[i]:
                obs[i], _, done[i], info[i] = envs[i].step(queues[i].pop(0))
    return [{"success": bool(info[i]["success"]), "steps": int(info[i]["steps"]), "replans": replans[i],
             "err2": err2[i], "ref2": ref2[i]} for i in range(n)]


def run_episode(env: Any, policy: ChunkPolicy, seed: int, reference: ChunkPolicy | None = None) -> dict[str, Any]:
    """One closed-loop episode (see :func:`run_episodes`)."""
    return run_episodes([env], policy, [seed], reference)[0]


# --------------------------------------------------------------------------------------------- workers
_W: dict[str, Any] = {}


def _serialize(model: Any) -> bytes:
    buf = io.BytesIO()
    torch.save(model, buf)  # in-memory hand-off to our own worker processes only; never written to disk
    return buf.getvalue()


def _worker_init(model_bytes: bytes, ref_bytes: bytes | None, rollout: RolloutConfig, condition: str) -> None:
    from qwam_hf.ops.dispatch import set_kernel_preference

    torch.set_num_threads(1)
    set_kernel_preference(rollout.kernel_preference)
    dev = torch.device(rollout.device)
    _W["model"] = torch.load(io.BytesIO(model_bytes), weights_only=False).to(dev).eval()
    _W["ref"] = torch.load(io.BytesIO(ref_bytes), weights_only=False).to(dev).eval() if ref_bytes else None
    _W["rollout"], _W["condition"], _W["env"] = rollout, condition, None
    import atexit

    atexit.register(_close_worker_env)


def _close_worker_env() -> None:
    for env in _W.get("env") or []:
        env.close()
    _W["env"] = None


def _worker_block(jobs: list[tuple[str, int, int]]) -> list[dict[str, Any]]:
    """Run one block (episodes of one task) in lockstep; keeps the block's environments for the next block."""
    task = jobs[0][0]
    rollout: RolloutConfig = _W["rollout"]
    envs = _W["env"] or []
    if envs and (envs[0].task != task or len(envs) < len(jobs)):
        for e in envs:
            e.close()
        envs = []
    if not envs:
        from qwam_hf.eval.closed_loop.env import MetaWorldEnv

        envs = [MetaWorldEnv(task, camera=rollout.camera, image_size=rollout.image_size, condition=_W["condition"],
                             max_episode_steps=rollout.max_episode_steps) for _ in jobs]
    _W["env"] = envs
    policy = ChunkPolicy(_W["model"], rollout)
    ref = ChunkPolicy(_W["ref"], rollout) if _W["ref"] is not None else None
    res = run_episodes(envs[: len(jobs)], policy, [s for _, _, s in jobs], ref)
    for r, (t, ep, seed) in zip(res, jobs):
        r.update(task=t, episode=ep, seed=seed)
    return res


def evaluate(
    model: Any,
    tasks: str | Iterable[str] = "dev",
    episodes_per_task: int = 50,
    condition: str = "clean",
    seed: int = 0,
    workers: int = 2,
    *,
    rollout: RolloutConfig | None = None,
    reference: Any | None = None,
    progress: bool = True,
    name: str | None = None,
) -> dict[str, Any]:
    """Closed-loop success of ``model`` on Meta-World v3 tasks.

    Args:
        model: any object with the WAM inference contract (float, or quantized by ``qwam_hf.quantize_model``).
        tasks: "dev" (10 MT10 tasks), "all" (50), a comma-separated string or a list of task names.
        episodes_per_task: N episodes per task; episode i of a task always has the same seed for a given ``seed``.
        condition: "clean" or "randomized" (evaluation-time visual domain randomization).
        seed: base seed of the evaluation episodes (independent of the demo/calibration seeds).
        workers: parallel worker processes (1 runs in this process, e.g. for a model on the GPU).
        rollout: chunking / episode settings (:class:`RolloutConfig`).
        reference: optional float model; then every replan also runs it on the same observation and noise
            and the result carries the action NRMSE ``sqrt(sum |a - a_ref|^2 / sum |a_ref|^2)``.

    Returns:
        dict with ``tasks`` (per task: successes, episodes, success_rate, ci95 (Wilson), mean_steps),
        ``average`` (mean success over tasks and its Wilson CI over the pooled episodes), ``episodes`` (one
        record per episode), settings and wall time.
    """
    from qwam_hf.eval.closed_loop._sim import require_sim

    rollout = rollout or RolloutConfig()
    if condition not in CONDITIONS:
        raise ValueError(f"Unknown condition {condition!r}; expected one of {CONDITIONS}.")
    task_list = resolve_tasks(tasks if isinstance(tasks, str) else list(tasks))
    if not isinstance(episodes_per_task, int) or episodes_per_task < 1:
        raise ValueError(f"episodes_per_task must be a positive int, got {episodes_per_task!r}.")
    if not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be a positive int, got {workers!r}.")
    dims = check_policy(model, rollout)
    check_rollout_device(rollout)
    if reference is not None:
        check_policy(reference, rollout)
    require_sim(render=True)  # clear error before any process starts; exports MUJOCO_GL for the workers
    jobs = [(t, i, episode_seed("eval", t, i, seed)) for t in task_list for i in range(episodes_per_task)]
    t0 = time.perf_counter()
    records: list[dict[str, Any]] = []
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(jobs), desc=f"{name or 'eval'} [{condition}]", unit="ep")
    # fixed blocks of <= batch_episodes episodes of one task: the block structure (and so the batched model
    # calls) does not depend on the number of workers, so results are identical for any ``workers``
    bsz = max(1, int(rollout.batch_episodes))
    blocks = [jobs[i:i + min(bsz, episodes_per_task - (i % episodes_per_task))]
              for i in range(0, len(jobs), 1) if (i % episodes_per_task) % bsz == 0]
    if workers == 1:
        _worker_init(_serialize(model), _serialize(reference) if reference is not None else None, rollout, condition)
        results_iter = (_worker_block(b) for b in blocks)
        pool = None
    else:
        from concurrent.futures import ProcessPoolExecutor, as_completed
        import multiprocessing as mp

        pool = ProcessPoolExecutor(
            workers, mp_context=mp.get_context("spawn"), initializer=_worker_init,
            initargs=(_serialize(model), _serialize(reference) if reference is not None else None, rollout, condition))
        futures = [pool.submit(_worker_block, b) for b in blocks]
        results_iter = (f.result() for f in as_completed(futures))
    try:
        for rs in results_iter:
            records.extend(rs)
            if bar is not None:
                s = sum(x["success"] for x in records)
                bar.update(len(rs))
                bar.set_postfix(success=f"{s}/{len(records)} ({100 * s / len(records):.1f}%)")
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
        else:
            _close_worker_env()
            _W.clear()
        if bar is not None:
            bar.close()
    records.sort(key=lambda r: (task_list.index(r["task"]), r["episode"]))
    per_task = {}
    for t in task_list:
        rs = [r for r in records if r["task"] == t]
        s = sum(r["success"] for r in rs)
        lo, hi = wilson_interval(s, len(rs))
        entry = {"successes": s, "episodes": len(rs), "success_rate": s / len(rs), "ci95": [lo, hi],
                 "mean_steps": float(np.mean([r["steps"] for r in rs]))}
        if reference is not None:
            ref2 = sum(r["ref2"] for r in rs)
            entry["action_nrmse"] = float(np.sqrt(sum(r["err2"] for r in rs) / ref2)) if ref2 > 0 else 0.0
        per_task[t] = entry
    total_s = sum(r["success"] for r in records)
    lo, hi = wilson_interval(total_s, len(records))
    average = {"success_rate": float(np.mean([v["success_rate"] for v in per_task.values()])),
               "successes": total_s, "episodes": len(records), "ci95": [lo, hi]}
    if reference is not None:
        ref2 = sum(r["ref2"] for r in records)
        average["action_nrmse"] = float(np.sqrt(sum(r["err2"] for r in records) / ref2)) if ref2 > 0 else 0.0
    for r in records:
        r.pop("err2", None)
        r.pop("ref2", None)
    return {"name": name, "condition": condition, "seed": seed, "episodes_per_task": episodes_per_task,
            "rollout": vars(rollout).copy(), "model_dims": dims, "tasks": per_task, "average": average,
            "episodes": records, "seconds": time.perf_counter() - t0, "workers": workers}
