"""QWAMConfig: validation, serialization round trips, registration with transformers + diffusers."""
from __future__ import annotations

import json
import subprocess
import sys
import tempfile

import pytest

from qwam_hf.hf.config import METHODS, QWAMConfig
from qwam_hf.hf.format import FORMAT_VERSION


@pytest.mark.parametrize("method", METHODS)
def test_every_method_round_trips(method):
    cfg = QWAMConfig(method=method, rank=16, rank_per_layer={"a.b": 8}, hadamard_cap_per_layer={"a.c": 1}, targets=["blocks.*"],
                     modules_to_not_convert=["proj_in"], asp_experts=["action"], calibration="aog.safetensors")
    d = cfg.to_dict()
    assert d["quant_method"] == "qwam" and json.loads(json.dumps(d)) == d
    assert QWAMConfig.from_dict(d) == cfg
    assert QWAMConfig.from_dict(json.loads(cfg.to_json_string(use_diff=False))) == cfg
    assert QWAMConfig.from_dict(json.loads(cfg.to_json_string())) == cfg  # the diff dict reloads too


def test_diff_dict_and_quant_method_value():
    cfg = QWAMConfig(rank=16)
    assert cfg.to_diff_dict() == {"quant_method": "qwam", "format_version": FORMAT_VERSION, "rank": 16}
    assert cfg.quant_method == "qwam" and cfg.quant_method.value == "qwam"  # diffusers reads .value
    assert hash(cfg.quant_method) == hash("qwam")  # dict lookups by the plain string work


@pytest.mark.parametrize(
    "kwargs, field, allowed",
    [
        ({"method": "gptq"}, "method", "qwam"),
        ({"bits": 8}, "bits", "[4]"),
        ({"bits": True}, "bits", "[4]"),
        ({"group_size": 64}, "group_size", "32"),
        ({"rank": -1}, "rank", "[0, 4096]"),
        ({"rank": 2.5}, "rank", "[0, 4096]"),
        ({"rank_per_layer": {"x": -3}}, "rank_per_layer['x']", "[0, 4096]"),
        ({"rank_per_layer": [1]}, "rank_per_layer", "dict"),
        ({"alpha": 1.5}, "alpha", "[0, 1]"),
        ({"alpha": "0.5"}, "alpha", "[0, 1]"),
        ({"hadamard_cap": 1000}, "hadamard_cap", "power of two"),
        ({"hadamard_cap": 0}, "hadamard_cap", "power of two"),
        ({"hadamard_cap_per_layer": {"x": 48}}, "hadamard_cap_per_layer['x']", "power of two"),
        ({"hadamard_cap_per_layer": [1]}, "hadamard_cap_per_layer", "dict"),
        ({"targets": [""]}, "targets", "patterns"),
        ({"modules_to_not_convert": 3}, "modules_to_not_convert", "patterns"),
        ({"asp_experts": None}, "asp_experts", "'auto'"),
        ({"calibration": 3}, "calibration", "AOGStats"),
        ({"kernel_preference": "cuda"}, "kernel_preference", "reference"),
        ({"format_version": 0}, "format_version", ">= 1"),
        ({"converted_modules": {"a": 1}}, "converted_modules", "dict"),
    ],
)
def test_bad_values_name_the_field(kwargs, field, allowed):
    with pytest.raises(ValueError) as e:
        QWAMConfig(**kwargs)
    msg = str(e.value)
    assert f"QWAMConfig.{field}" in msg and allowed in msg


def test_single_string_expert_is_a_list():
    assert QWAMConfig(asp_experts="action").asp_experts == ["action"]


def test_unknown_field_and_newer_format():
    with pytest.raises(ValueError, match="unknown fields \\['blocksize'\\]"):
        QWAMConfig(blocksize=3)
    with pytest.raises(ValueError, match=f"format version {FORMAT_VERSION + 1}, newer.*upgrade qwam_hf"):
        QWAMConfig.from_dict({"quant_method": "qwam", "format_version": FORMAT_VERSION + 1, "new_field": 1})
    with pytest.raises(ValueError, match="quant_method must be 'qwam'"):
        QWAMConfig(quant_method="gptq")


def test_update_revalidates():
    cfg = QWAMConfig()
    assert cfg.update(rank=8, foo=1) == {"foo": 1} and cfg.rank == 8
    with pytest.raises(ValueError, match="QWAMConfig.rank"):
        cfg.update({"rank": -2})


def test_conflicts_only_count_fields_the_user_set():
    ckpt = QWAMConfig(rank=16, method="qwam")
    assert QWAMConfig(kernel_preference="reference").conflicts_with(ckpt) == []
    assert QWAMConfig(rank=16).conflicts_with(ckpt) == []
    (c,) = QWAMConfig(rank=8).conflicts_with(ckpt)
    assert "rank: passed 8, checkpoint has 16" == c


def _run(code: str) -> str:
    # cwd outside the repo: the repo root's kernels/ folder would shadow Hugging Face's `kernels` package
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                       env={"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"}, cwd=tempfile.gettempdir())
    assert r.returncode == 0, r.stderr[-3000:]
    return r.stdout


def test_import_is_lazy_then_registers_both_libraries():
    out = _run(
        "import sys, qwam_hf\n"
        "print('transformers' in sys.modules, 'diffusers' in sys.modules)\n"
        "import transformers.quantizers.auto as t, diffusers.quantizers.auto as d\n"
        "from qwam_hf.hf.quantizer import QWAMHfQuantizer, QWAMDiffusersQuantizer\n"
        "print(t.AUTO_QUANTIZER_MAPPING['qwam'] is QWAMHfQuantizer, d.AUTO_QUANTIZER_MAPPING['qwam'] is QWAMDiffusersQuantizer)\n"
        "print(t.AUTO_QUANTIZATION_CONFIG_MAPPING['qwam'] is d.AUTO_QUANTIZATION_CONFIG_MAPPING['qwam'] is qwam_hf.QWAMConfig)\n"
        "from qwam_hf.hf.register import register_quantizers; register_quantizers(eager=True); register_quantizers()\n"
        "print('ok')\n"
    )
    assert out.split() == ["False", "False", "True", "True", "True", "ok"]


def test_registration_when_libraries_were_imported_first():
    out = _run(
        "import diffusers.quantizers.auto as d, transformers.quantizers.auto as t\n"
        "import qwam_hf\n"
        "print('qwam' in d.AUTO_QUANTIZER_MAPPING, 'qwam' in t.AUTO_QUANTIZER_MAPPING)\n"
    )
    assert out.split() == ["True", "True"]


def test_diffusers_without_mappings_says_what_to_install():
    out = _run(
        "import diffusers.quantizers.auto as d\n"
        "del d.AUTO_QUANTIZER_MAPPING\n"
        "from qwam_hf.hf.register import register_diffusers, QWAMRegistrationError\n"
        "try:\n    register_diffusers()\nexcept QWAMRegistrationError as e:\n    print(e)\n"
    )
    assert "AUTO_QUANTIZER_MAPPING" in out and "diffusers>=0.35" in out


def test_pipeline_quantization_config_resolves_for_both_libraries():
    from diffusers import PipelineQuantizationConfig

    pq = PipelineQuantizationConfig(quant_backend="qwam", quant_kwargs={"method": "rtn", "rank": 0})
    for is_diffusers in (True, False):
        cfg = pq._resolve_quant_config(is_diffusers=is_diffusers, module_name="transformer")
        assert isinstance(cfg, QWAMConfig) and cfg.method == "rtn"


@pytest.mark.parametrize(
    "first",
    [
        "from qwam_hf import QWAMConfig",  # our config imports diffusers' mixin, which imports diffusers.quantizers.auto
        "import qwam_hf, torch; qwam_hf.quantize_model(torch.nn.Sequential(torch.nn.Linear(32, 32)), qwam_hf.QWAMConfig(method='rtn'))",
        "from diffusers import ModelMixin",
    ],
)
def test_registration_survives_any_import_order(first):
    out = _run(
        "import warnings; warnings.simplefilter('error')\n"
        f"import qwam_hf\n{first}\n"
        "import diffusers.quantizers.auto as d, transformers.quantizers.auto as t\n"
        "print('qwam' in d.AUTO_QUANTIZER_MAPPING, 'qwam' in t.AUTO_QUANTIZER_MAPPING)\n"
    )
    assert out.split() == ["True", "True"]
