"""The documentation: generated tables match the code, pages stay in the repository, the README is short."""

import importlib.util
import re
from pathlib import Path

import pytest

REPOSITORY = Path(__file__).resolve().parent.parent
DOCS = REPOSITORY / "docs"
README_LIMIT_BYTES = 15 * 1024


def load_tables_script():
    spec = importlib.util.spec_from_file_location("knobs_table", REPOSITORY / "scripts" / "knobs_table.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def tables():
    return load_tables_script()


def pages_with_tables(tables) -> list[Path]:
    return [page for page in sorted(DOCS.glob("*.md")) if tables.BLOCK.search(page.read_text())]


def test_generated_tables_are_up_to_date(tables):
    pages = pages_with_tables(tables)
    names = {match.group(2) for page in pages for match in tables.BLOCK.finditer(page.read_text())}
    assert names == set(tables.TABLES), "every generated table appears in a page"
    for page in pages:
        text = page.read_text()
        assert text == tables.filled(text), f"stale: python scripts/knobs_table.py --write docs/{page.name}"


def test_knob_tables_name_every_knob(tables):
    from transfusor_env.envs.cut_in import CUT_IN_SCENARIO_DEFAULTS
    from transfusor_env.envs.settings import TransfusorSettings, knob_rows

    transfusor = tables.transfusor_table()
    for key, _, _ in knob_rows(TransfusorSettings):
        assert f"| `{key}` |" in transfusor
    scenario = tables.cut_in_scenario_table()
    for key in CUT_IN_SCENARIO_DEFAULTS:
        assert f"| `{key}` |" in scenario


def test_env_table_has_every_registered_id(tables):
    from transfusor_env import ENV_IDS

    header = tables.env_defaults_table().splitlines()[0]
    assert all(f"`{env_id}`" in header for env_id in ENV_IDS)


def test_unknown_generated_table_is_refused(tables):
    with pytest.raises(ValueError, match="unknown generated table 'nope'"):
        tables.filled("<!-- generated: nope -->\n<!-- end generated -->")


def test_evaluation_summary_follows_the_json(tables, tmp_path):
    import json

    document = json.loads((DOCS / "evaluation.json").read_text())
    document["models"]["transfusor"]["mean"]["1.0"]["c1"] = 0.123
    changed = tmp_path / "evaluation.json"
    changed.write_text(json.dumps(document))
    transfusor_row = tables.evaluation_summary_table(changed).split("\n")[2]
    assert transfusor_row.startswith("| `transfusor` |")
    assert transfusor_row.split("|")[4].strip().startswith("0.12 / ")


def test_docs_point_inside_the_repository():
    texts = {path: path.read_text() for path in [REPOSITORY / "README.md", REPOSITORY / "mkdocs.yml"]}
    texts.update({path: path.read_text() for path in DOCS.rglob("*.md")})
    for path, text in texts.items():
        assert "../shared" not in text and "/work/" not in text, path


def test_readme_is_short_and_links_existing_pages():
    readme = (REPOSITORY / "README.md").read_text()
    assert len(readme.encode()) <= README_LIMIT_BYTES
    for target in re.findall(r"\]\((docs/[^)#]+)", readme):
        assert (REPOSITORY / target).is_file(), target


def test_readme_results_are_the_main_jobs_comparison_table():
    """The README's results table is the main job's stress_test/comparison.md, as docs/ holds it."""
    comparison = (DOCS / "stress_test_comparison.md").read_text().strip()
    assert comparison.startswith("| crash probability [95% CI] |")
    assert comparison in (REPOSITORY / "README.md").read_text()
