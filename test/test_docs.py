"""The README a newcomer reads in five minutes: at most 200 lines, and every document it
points at exists."""
import re

from conftest import ROOT


def test_the_readme_is_short_and_its_links_resolve():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 200
    links = re.findall(r"\]\(([^)#]+)", text)
    assert links, "the README links to its details"
    missing = [link for link in links if not link.startswith("http")
               and not (ROOT / link).exists()]
    assert missing == [], missing
