"""A real closed-loop episode with a tiny untrained WAM, float and quantized, with identical seeds."""
from __future__ import annotations

import pytest

from qwam_hf.eval.closed_loop._sim import sim_available

pytestmark = pytest.mark.skipif(not sim_available(), reason="needs the Meta-World simulator: pip install qwam_hf[sim]")


@pytest.fixture(scope="module")
def tiny():
    from qwam_hf.wams import from_preset

    return from_preset("fastwam", "tiny", seed=0).eval()


def test_one_episode_rollout_is_deterministic(tiny):
    from qwam_hf.eval.closed_loop.rollout import RolloutConfig, evaluate

    ro = RolloutConfig(max_episode_steps=12, execute_steps=5)
    a = evaluate(tiny, "reach", 1, "clean", seed=0, workers=1, rollout=ro, progress=False, reference=tiny)
    b = evaluate(tiny, "reach", 1, "clean", seed=0, workers=1, rollout=ro, progress=False)
    ep = a["episodes"][0]
    assert ep["steps"] == 12 and ep["replans"] == 3  # ceil(12 / 5) chunks
    assert a["episodes"][0]["seed"] == b["episodes"][0]["seed"]
    assert a["tasks"]["reach-v3"]["episodes"] == 1
    lo, hi = a["tasks"]["reach-v3"]["ci95"]
    assert 0.0 <= lo <= a["tasks"]["reach-v3"]["success_rate"] <= hi <= 1.0
    assert a["average"]["action_nrmse"] == 0.0  # a model against itself, same noise


def test_randomized_rollout_and_results_writer(tiny, tmp_path):
    import json

    from qwam_hf.eval.closed_loop.rollout import RolloutConfig, evaluate
    from qwam_hf.eval.closed_loop.results import write_results

    ro = RolloutConfig(max_episode_steps=8, execute_steps=8)
    rows = []
    for method in ("bf16", "rtn"):
        row = {"method": method, "label": method, "precision": "W4A4", "bpw": 4.5, "memory_mb": 1.0}
        for cond in ("clean", "randomized"):
            row[cond] = evaluate(tiny, "push", 1, cond, seed=3, workers=1, rollout=ro, progress=False)
        rows.append(row)
    paths = write_results(rows, tmp_path, "t", title="test")
    md = open(paths["md"]).read()
    assert "| Method | Precision | BPW | Clean" in md and "within the noise" in md
    data = json.loads(open(paths["json"]).read())
    assert data["rows"][1]["randomized"]["episodes"][0]["steps"] == 8


def test_benchmark_run_writes_table(tiny, tmp_path):
    import argparse
    import json

    from qwam_hf.eval.closed_loop.benchmark import add_arguments, run

    tiny.save_pretrained(tmp_path / "m")
    args = add_arguments(argparse.ArgumentParser()).parse_args(
        ["--model", str(tmp_path / "m"), "--tasks", "reach", "--episodes", "1", "--methods", "bf16,rtn",
         "--conditions", "clean", "--workers", "1", "--max-steps", "4", "--out", str(tmp_path / "res"), "--name", "x"])
    rows = run(args)
    assert [r["method"] for r in rows] == ["bf16", "rtn"]
    assert rows[1]["bpw"] == pytest.approx(4.5) and rows[1]["memory_mb"] < rows[0]["memory_mb"]
    assert 0.0 < rows[1]["clean"]["average"]["action_nrmse"] < 1.0
    data = json.loads((tmp_path / "res" / "x.json").read_text())
    assert data["rows"][0]["clean"]["episodes_per_task"] == 1
    assert "| Method | Precision | BPW |" in (tmp_path / "res" / "x.md").read_text()


def test_benchmark_stopped_part_way_keeps_the_cells_it_finished(tiny, tmp_path, monkeypatch):
    """The results files are rewritten after every cell: a run killed in its second cell keeps the first."""
    import argparse
    import json

    from qwam_hf.eval.closed_loop import benchmark

    real = benchmark.E.evaluate
    calls = []

    def evaluate(*a, **kw):
        calls.append(a[3])
        if len(calls) == 2:
            raise KeyboardInterrupt  # stands for the time limit's kill in the middle of the randomized cell
        return real(*a, **kw)

    monkeypatch.setattr(benchmark.E, "evaluate", evaluate)
    tiny.save_pretrained(tmp_path / "m")
    args = benchmark.add_arguments(argparse.ArgumentParser()).parse_args(
        ["--model", str(tmp_path / "m"), "--tasks", "reach", "--episodes", "1", "--methods", "bf16,rtn",
         "--conditions", "clean,randomized", "--workers", "1", "--max-steps", "4", "--out", str(tmp_path / "res"),
         "--name", "x"])
    with pytest.raises(KeyboardInterrupt):
        benchmark.run(args)
    assert calls == ["clean", "randomized"]
    data = json.loads((tmp_path / "res" / "x.json").read_text())
    assert [r["method"] for r in data["rows"]] == ["bf16"]
    assert data["rows"][0]["clean"]["average"]["episodes"] == 1 and "randomized" not in data["rows"][0]
    md = (tmp_path / "res" / "x.md").read_text()
    assert "| Method | Precision | BPW |" in md and "float" in md


def test_benchmark_calibrates_on_other_tasks_than_it_evaluates(tiny, tmp_path, capsys):
    import argparse
    import json

    from qwam_hf.eval.closed_loop.benchmark import add_arguments, run

    tiny.save_pretrained(tmp_path / "m")
    args = add_arguments(argparse.ArgumentParser()).parse_args(
        ["--model", str(tmp_path / "m"), "--tasks", "reach", "--episodes", "1", "--methods", "qwam",
         "--conditions", "clean", "--workers", "1", "--max-steps", "4", "--out", str(tmp_path / "res"), "--name", "x",
         "--calib-tasks", "reach,push", "--calib-seed", "5", "--num-probes", "2", "--calib-device", "cpu"])
    run(args)
    assert "[eval] calibrated on 16 samples" in capsys.readouterr().out  # 8 frames of each calib task's episode
    meta = json.loads((tmp_path / "res" / "x.json").read_text())["meta"]
    assert meta["tasks"] == "reach-v3" and meta["calib_tasks"] == "reach,push" and meta["calib_seed"] == 5
    assert meta["calib_device"].startswith("cpu (") and meta["device"] == meta["calib_device"]


def test_benchmark_hadamard_cap_reaches_the_config(tiny, tmp_path):
    import argparse
    import json

    from qwam_hf.eval.closed_loop.benchmark import add_arguments, run

    tiny.save_pretrained(tmp_path / "m")
    base = ["--model", str(tmp_path / "m"), "--tasks", "reach", "--episodes", "1", "--methods", "smooth_rotate",
            "--conditions", "clean", "--workers", "1", "--max-steps", "4", "--out", str(tmp_path / "res")]
    parse = add_arguments(argparse.ArgumentParser()).parse_args
    with pytest.raises(ValueError, match="hadamard_cap must be a power of two"):
        run(parse(base + ["--name", "bad", "--hadamard-cap", "3"]))
    assert not (tmp_path / "res" / "bad.json").exists()  # refused before any rollout
    nrmse = {}
    for cap in ("1", "1024"):
        run(parse(base + ["--name", f"cap{cap}", "--hadamard-cap", cap]))
        data = json.loads((tmp_path / "res" / f"cap{cap}.json").read_text())
        assert data["meta"]["hadamard_cap"] == int(cap)
        nrmse[cap] = data["rows"][0]["clean"]["average"]["action_nrmse"]
    assert nrmse["1"] != nrmse["1024"]  # the rotation is really off at cap 1
    # per layer: a file {layer: cap}; unreadable, or naming a bad cap, is refused before any rollout
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="cannot read a JSON"):
        run(parse(base + ["--name", "badfile", "--hadamard-cap-per-layer", str(tmp_path / "bad.json")]))
    from qwam_hf.wams.adapter import get_adapter

    names = list(get_adapter(tiny).resolve(tiny))
    (tmp_path / "cap3.json").write_text(json.dumps({names[0]: 3}))
    with pytest.raises(ValueError, match="hadamard_cap_per_layer"):
        run(parse(base + ["--name", "cap3", "--hadamard-cap-per-layer", str(tmp_path / "cap3.json")]))
    assert not any((tmp_path / "res" / f"{n}.json").exists() for n in ("badfile", "cap3"))
    (tmp_path / "all1.json").write_text(json.dumps({n: 1 for n in names}))
    run(parse(base + ["--name", "per_layer", "--hadamard-cap-per-layer", str(tmp_path / "all1.json")]))
    data = json.loads((tmp_path / "res" / "per_layer.json").read_text())
    assert data["meta"]["hadamard_cap_per_layer"] == str(tmp_path / "all1.json")
    assert data["rows"][0]["clean"]["average"]["action_nrmse"] == nrmse["1"]  # every layer off = cap 1


def test_benchmark_refuses_an_empty_method_or_condition_list(tmp_path):
    import argparse

    from qwam_hf.eval.closed_loop.benchmark import add_arguments, run

    for flag in ("--methods", "--conditions"):
        args = add_arguments(argparse.ArgumentParser()).parse_args([flag, " , ", "--out", str(tmp_path)])
        with pytest.raises(ValueError, match="name at least one method"):
            run(args)
