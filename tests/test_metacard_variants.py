"""MetaCARD's registered variants (default, no-lcard, full, scale-free) and their selection in studies
(``harness study ablation --variants ...``)."""

from __future__ import annotations

import pytest

from harness.cli import main
from harness.config.run_config import resolve
from harness.studies.grid import expand
from harness.studies.study import ABLATION_VARIANTS, StudyOptions, make_plan


def test_full_uses_context_aware_features_on_every_family_and_default_takes_the_papers_permission() -> None:
    for env in ("door-close", "point-robot", "half-cheetah-dir"):  # reward-only families
        assert not resolve("metacard", env).algo.phi_uses_z
        assert resolve("metacard", env, variant="full").algo.phi_uses_z
    assert resolve("metacard", "point-robot-wind").algo.phi_uses_z  # dynamics: φ(s', z) either way


def test_variants_change_only_what_they_name() -> None:
    base = resolve("metacard", "door-close").algo
    assert resolve("metacard", "door-close", variant="no-lcard").algo == type(base)(**{**vars(base), "beta": 0.0})
    scale_free = resolve("metacard", "door-close", variant="scale-free").algo
    assert scale_free.card_form == "scale_free" and scale_free.beta == base.beta
    assert base.card_form == "paper" and base.kl_reduction == "sum"
    assert resolve("metacard", "door-close", variant="strong-lcard").algo.beta == 1.0  # BETA_MAX


def test_ablation_study_selects_the_variants_given() -> None:
    assert make_plan("ablation", StudyOptions()).variants == ABLATION_VARIANTS == ("default", "no-lcard")
    plan = make_plan("ablation", StudyOptions(envs=("door-close",), variants=("default", "no-lcard", "full")))
    assert plan.variants == ("default", "no-lcard", "full")
    cells = expand(plan.methods, plan.envs, (0,), "smoke", plan.variants)
    assert [(c.config.variant, c.config.algo.phi_uses_z, c.config.algo.beta) for c in cells] == [
        ("default", False, 0.01),
        ("no-lcard", False, 0.0),
        ("full", True, 0.01),
    ]
    assert make_plan("paper_table", StudyOptions(variants=("full",))).variants == ("full",)


def test_an_unknown_variant_in_a_study_is_one_line_and_exit_2(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    argv = ["study", "ablation", "--envs", "point-robot", "--variants", "default", "bogus", "--tracking-uri", uri]
    assert main([*argv, "--workers", "1", "--checkpoint-dir", str(tmp_path / "ck")]) == 2
    err = capsys.readouterr().err.strip()
    valid = "default, no-lcard, full, scale-free, strong-lcard"
    assert err == f"harness: error: unknown variant 'bogus' for metacard; valid: {valid}"
