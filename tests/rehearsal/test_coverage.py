"""A config file no rehearsal runs fails here: every YAML under configs/ is a run file, a sweep or a fragment that a
rehearsal (tests/rehearsal/runs.py), scripts/whole_path.sh or a fixture's prepare / export uses, or one they include."""

from __future__ import annotations

from tests.rehearsal.runs import CONFIGS, PREDICT, ROOT, RUNS, covered, sweep_points


def test_every_config_file_is_rehearsed():
    shipped = {str(p.relative_to(ROOT)) for p in CONFIGS.rglob("*.yaml")}
    missing = sorted(shipped - covered())
    assert not missing, (
        f"no rehearsal runs {missing}: add a run file to RUNS in tests/rehearsal/runs.py (and say there how it is "
        "launched), a sweep needs nothing more"
    )


def test_the_registry_names_only_shipped_files():
    for name, run in {**RUNS, **sweep_points()}.items():
        for path in (*run.configs, *run.files):
            assert (ROOT / path).is_file(), (name, path)
    for name, (config, *_) in PREDICT.items():
        assert name in RUNS and (config is None or (ROOT / config).is_file()), name


def test_a_new_run_file_would_fail(tmp_path, monkeypatch):
    """The check above is not vacuous: a run file added to configs/ and to no rehearsal is reported."""
    import tests.rehearsal.runs as runs

    fake = tmp_path / "configs"
    for p in CONFIGS.rglob("*.yaml"):
        (fake / p.relative_to(CONFIGS)).parent.mkdir(parents=True, exist_ok=True)
        (fake / p.relative_to(CONFIGS)).write_text(p.read_text())
    (fake / "finetune" / "openlanev2_C.yaml").write_text("model:\n  init_args:\n    scheme: lora\n")
    monkeypatch.setattr(runs, "ROOT", tmp_path)
    monkeypatch.setattr(runs, "CONFIGS", fake)
    shipped = {str(p.relative_to(tmp_path)) for p in fake.rglob("*.yaml")}
    assert shipped - runs.covered() == {"configs/finetune/openlanev2_C.yaml"}
