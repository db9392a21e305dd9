"""bench.rerun_cost's edits: the docstring edit changes no normalised source, the departure edit one variant."""

import shutil
from pathlib import Path

import pytest

from bench import rerun_cost
from bench.keys import normalised_source
from bench.variants import load

ROOT = Path(__file__).resolve().parents[1]


def _tree(tmp_path: Path) -> Path:
    for name in (rerun_cost.DOCSTRING_FILE, "bench/variants.yaml"):
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / name, tmp_path / name)
    return tmp_path


def test_the_docstring_edit_changes_the_text_and_no_normalised_source(tmp_path):
    tree = _tree(tmp_path)
    module = rerun_cost.DOCSTRING_FILE.removesuffix(".py").replace("/", ".")
    before_text = (tree / rerun_cost.DOCSTRING_FILE).read_text()
    before = normalised_source(module, tree)
    rerun_cost.edit_docstring(tree)
    assert (tree / rerun_cost.DOCSTRING_FILE).read_text() != before_text
    assert normalised_source(module, tree) == before


def test_the_departure_edit_changes_that_departure_alone(tmp_path):
    tree = _tree(tmp_path)
    before = load(tree / "bench" / "variants.yaml").variants
    said = rerun_cost.edit_departure(tree)
    after = load(tree / "bench" / "variants.yaml").variants
    assert "bench/variants.yaml" in said
    changed = sorted(slug for slug in before if before[slug].overrides != after[slug].overrides)
    assert changed == ["paper_estimator_steps", "paper_form"]
    assert "club.estimator_steps=2" in after["paper_estimator_steps"].overrides


def test_a_tree_without_the_departure_is_refused_by_name(tmp_path):
    (tmp_path / "bench").mkdir()
    with pytest.raises(rerun_cost.EditError, match="0 YAML files hold"):
        rerun_cost.edit_departure(tmp_path)
