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


def _campaign2_clause(readme: str) -> str:
    """The README's sentence on where the campaign again (RESULTS.md §5) stands."""
    m = re.search(r"\(RESULTS\.md §5; (.*?)\)\.", readme, re.DOTALL)
    assert m, "README: the clause '(RESULTS.md §5; ...).' on campaign2 is missing"
    return m.group(1)


def test_the_readme_quotes_campaign2_as_results_md_has_it():
    """The count of complete runs is RESULTS.md §5's (its per-car table), and every
    lap [s] and ratio the clause quotes is one RESULTS.md holds."""
    results = (ROOT / "experiments" / "RESULTS.md").read_text(encoding="utf-8")
    _, rest = results.split("<!-- campaign2:begin -->")
    section, _ = rest.split("<!-- campaign2:end -->")
    clause = _campaign2_clause(README.read_text(encoding="utf-8"))
    done = re.search(
        r"(\d) of its 9 runs complete|all (9) of its runs complete", clause
    )
    assert done, f"README: no 'N of its 9 runs complete' in {clause!r}"
    table = section.split("### Per car")[1].split("###")[0]
    per_car = re.findall(r"^\| \w+ \| (\d) of 3 \|", table, re.MULTILINE)
    count = int(done.group(1) or done.group(2))
    assert len(per_car) == 3 and count == sum(map(int, per_car))
    laps = re.findall(r"(\d+\.\d\d) s\b", clause)
    assert laps, clause
    for lap in laps:
        assert lap in results, f"README quotes {lap} s, which RESULTS.md does not hold"
    # Each ratio: a quoted lap over a car's QSS lap (§5's comparison table).
    qss = [
        float(q) for q in re.findall(r"^\| \w+ \|.*\| (\d\d\.\d\d) \|$", section, re.M)
    ]
    assert len(qss) == 3, "RESULTS.md §5: the comparison table's QSS column"
    ratios = {f"{float(lap) / q:.3f}" for lap in laps for q in qss}
    for ratio in re.findall(r"(\d\.\d{3}) x", clause):
        assert ratio in ratios, f"README's {ratio} x is no quoted lap over a QSS lap"


def _section(text: str, heading: str) -> str:
    """The lines of ``text`` under ``heading`` up to the next heading of any level."""
    _, rest = text.split(heading + "\n", 1)
    return re.split(r"^#+ ", rest, maxsplit=1, flags=re.MULTILINE)[0]


def test_the_readme_results_table_is_results_mds():
    """Each row of the README's results table against RESULTS.md: the median and
    range of both campaigns (§5's table beside the first campaign), the QSS and the
    classical controller's laps (§2), and the ratio recomputed from them."""
    results = (ROOT / "experiments" / "RESULTS.md").read_text(encoding="utf-8")
    beside = _section(results, "### Beside the first campaign (complete runs only)")
    campaigns = {
        car: (first, again, qss)
        for car, first, again, qss in re.findall(
            r"^\| (\w+) \| (\d+\.\d\d \[[\d., ]+\]) \(3\) \| (\d+\.\d\d \[[\d., ]+\]) "
            r"\(3\) \| (\d+\.\d\d) \|$",
            beside,
            re.MULTILINE,
        )
    }
    assert sorted(campaigns) == ["active", "fixed_split", "passive"], beside
    headings = {
        "active": "active 4WD",
        "passive": "passive 4WD",
        "fixed_split": "fixed-split 4WD",
    }
    readme = _section(README.read_text(encoding="utf-8"), "## Results")
    rows = re.findall(r"^\| (active|passive|fixed split) \|(.*)\|$", readme, re.M)
    assert len(rows) == 3, readme[:2000]

    def as_readme(cell: str) -> str:
        """RESULTS.md's "85.05 [82.23, 92.25]" as the README writes it."""
        median, low, high = re.findall(r"\d+\.\d\d", cell)
        return f"{median} s ({low}-{high})"

    for name, rest in rows:
        car = name.replace(" ", "_")
        first, again, qss = campaigns[car]
        refs = _section(results, "### " + headings[car])
        controller = re.search(
            r"\| classical controller, standing-start lap \| (\d+\.\d\d) s \|", refs
        ).group(1)
        assert re.search(rf"\| QSS standing-start lap \| {qss} s \|", refs)
        ratio = f"{float(again.split()[0]) / float(qss):.3f}"
        expected = [as_readme(again), ratio, f"{qss} s", f"{controller} s"]
        assert [c.strip() for c in rest.split("|")] == [*expected, as_readme(first)]
