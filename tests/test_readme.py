"""The README and the docs pages: their relative links resolve, and the README's
Python example runs."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PAGES = [README, *sorted((ROOT / "docs").glob("*.md"))]

_FENCE = re.compile(r"^```.*?^```", re.DOTALL | re.MULTILINE)
_CODE_SPAN = re.compile(r"`[^`\n]*`")
# [text](target) and ![alt](target); the target ends at whitespace or ")".
_LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")


def links(text: str) -> list[str]:
    """The link and image targets of markdown text, outside code."""
    text = _CODE_SPAN.sub("", _FENCE.sub("", text))
    return _LINK.findall(text)


def test_link_pattern():
    text = "a [b](c.md#x) ![d](e/f.png) `[g](h)` [i](https://j)\n```\n[k](l)\n```\n"
    assert links(text) == ["c.md#x", "e/f.png", "https://j"]


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(page: Path):
    missing = []
    for target in links(page.read_text(encoding="utf-8")):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.IGNORECASE):
            continue  # http(s), mailto, ...
        path = target.split("#", 1)[0]
        if not path:
            continue  # an anchor on the same page
        if not (page.parent / path).exists():
            missing.append(target)
    assert not missing, (
        f"{page.relative_to(ROOT)}: links that do not resolve: {missing}"
    )


def test_readme_cars_example_runs():
    text = README.read_text(encoding="utf-8")
    heading = text.index("\n## The cars in Python")
    match = re.search(
        r"^```python\n(.*?)^```", text[heading:], re.DOTALL | re.MULTILINE
    )
    assert match, "no ```python block after '## The cars in Python'"
    namespace: dict = {}
    exec(compile(match.group(1), "README.md: The cars in Python", "exec"), namespace)
    info, infos = namespace["info"], namespace["infos"]
    assert float(info["speed"]) > 0.0
    assert infos["speed"].shape == (500,)
