"""The README's numbers that the repository itself determines, each checked against its source, so that none goes
stale silently: the files' sizes, the mutation check's count, the fast suite's count, and every committed page
reachable from the README in at most two links. (The results table is plot.py's, checked in test_plot.py; the diff
counts in test_cli.py.)"""
import re
import sys

from algo_helpers import run_child
from conftest import ROOT

README = " ".join((ROOT / "README.md").read_text().split())


def links(page):
    """The repository files a markdown page links to."""
    return {(page.parent / target).resolve() for target in re.findall(r"\]\(([^)#:]+)(?:#[^)]*)?\)", page.read_text())}


def test_the_readmes_file_sizes_are_the_files():
    """The fence's line in each file and the plumbing's length, as the README gives them."""
    said = re.search(r"`# Plumbing` fence \(ddpg\.py (\d+) lines, td3\.py (\d+), ddpgpp\.py (\d+)\), then the "
                     r"plumbing, the same (\d+) lines in all three", README)
    assert said, "the README no longer gives the files' sizes in the sentence this test reads"
    fences, plumbing = [], set()
    for name in ("ddpg", "td3", "ddpgpp"):
        lines = (ROOT / f"{name}.py").read_text().splitlines()
        fence = next(i for i, line in enumerate(lines) if line.startswith("# Plumbing"))  # (the banner's 2nd line)
        fences.append(fence - 1)  # the lines above the banner
        plumbing.add(len(lines) - fence + 1)
    assert [int(n) for n in said.groups()] == [*fences, *plumbing]


def test_the_readmes_mutation_count_is_the_checks():
    from test_mutations import MUTATIONS
    assert f"breaks the files {len(MUTATIONS)} ways" in README


def test_the_readmes_fast_suite_count_is_what_pytest_collects():
    said = re.search(r"the fast suite alone \((\d+) tests", README)
    out = run_child([sys.executable, "-m", "pytest", "--co", "-q", "-m", "not slow", "-p", "no:cacheprovider"], 120,
                    cwd=ROOT).stdout
    collected = re.search(r"(\d+)/\d+ tests collected", out)
    assert said and collected and said[1] == collected[1], out[-300:]


def test_every_committed_page_is_reachable_from_the_readme_in_two_links():
    pages = {p.resolve() for p in (ROOT / "results").glob("*.md")} | {p.resolve() for p in (ROOT / "docs").glob("*.md")}
    first = links(ROOT / "README.md")
    second = set().union(*(links(p) for p in first if p.suffix == ".md" and p.is_file()))
    assert sorted(str(p.relative_to(ROOT)) for p in pages - first - second) == []
