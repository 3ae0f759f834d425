"""topogpt.cli: the CPU bf16 fallback (the main job asks for bf16-mixed)."""

from pathlib import Path

import pytest
from jsonargparse import Namespace

import topogpt.cli as cli
from tests.configs.test_configs_parse import BASE, CONFIGS, _parse


@pytest.mark.parametrize(
    ("precision", "accelerator", "supported", "expected"),
    [
        ("bf16-mixed", "cpu", False, "32-true"),
        ("bf16-true", "cpu", False, "32-true"),
        ("bf16-mixed", "cpu", True, "bf16-mixed"),
        ("bf16-mixed", "gpu", False, "bf16-mixed"),  # GPUs are not this check's business
        ("32-true", "cpu", False, "32-true"),
    ],
)
def test_cpu_bf16_fallback(precision, accelerator, supported, expected, monkeypatch):
    monkeypatch.setattr(cli, "native_cpu_bf16", lambda: supported)
    trainer = Namespace(precision=precision, accelerator=accelerator)
    if expected != precision:
        with pytest.warns(UserWarning, match="without native bf16"):
            assert cli.cpu_bf16_fallback(trainer)
    else:
        assert not cli.cpu_bf16_fallback(trainer)
    assert trainer.precision == expected


def test_main_job_falls_back_to_fp32_on_a_cpu_without_bf16(monkeypatch):
    main_job = Path(CONFIGS) / "pretrain" / "carla_tiny.yaml"
    assert _parse(BASE, main_job).trainer.precision == ("bf16-mixed" if cli.native_cpu_bf16() else "32-true")
    monkeypatch.setattr(cli, "native_cpu_bf16", lambda: False)
    with pytest.warns(UserWarning, match="without native bf16"):
        assert _parse(BASE, main_job).trainer.precision == "32-true"
