"""The README and the docs site: a short README whose links resolve, the pages a user looks
for, no development diary, and the site's configuration naming every page."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
PAGES = ("index", "getting-started", "scenarios", "scenario-format", "robot", "robot-config", "base-station",
         "parameters", "logs", "controllers", "estimator", "drivers", "hil-world", "reliability", "performance",
         "results")
DIARY = re.compile(r"this stop|last stop|the stop before|of mine|issue [0-9]", re.IGNORECASE)


def _texts():
    yield ROOT / "README.md"
    yield from DOCS.rglob("*.md")


def test_the_readme_is_short_and_its_links_resolve():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 200
    assert text.count("make demo") >= 1 and text.count("make test") >= 1
    for target in re.findall(r"\]\(([^)#]+)\)", text):
        if not target.startswith("http"):
            assert (ROOT / target).exists(), f"README links to {target}, which does not exist"


def test_the_pages_a_user_looks_for_exist_and_are_in_the_site():
    config = (ROOT / "mkdocs.yml").read_text()
    for page in PAGES:
        assert (DOCS / f"{page}.md").exists(), page
        assert f"{page}.md" in config, f"{page}.md is not in mkdocs.yml's nav"


def test_no_development_diary_in_the_readme_or_the_docs():
    for path in _texts():
        hits = [line for line in path.read_text().splitlines() if DIARY.search(line)]
        assert not hits, f"{path.relative_to(ROOT)}: {hits[:3]}"
