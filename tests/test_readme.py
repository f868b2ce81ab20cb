"""The README's and docs' numbers that the repository itself determines, each checked against its source, so that
none goes stale silently: the files' sizes, the mutation check's count, the fast suite's count, the count of committed
policies, and every committed page reachable from the README in at most two links; and no committed text names a
machine's own folders. (The results table is plot.py's, checked in test_plot.py; the diff counts in test_cli.py.)"""
import re
import sys

from algo_helpers import run_child
from conftest import ROOT

README = " ".join((ROOT / "README.md").read_text().split())
TESTING = " ".join((ROOT / "docs" / "testing.md").read_text().split())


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
    assert f"breaks the files {len(MUTATIONS)} ways" in TESTING


def test_the_count_of_committed_policies_is_the_repositorys():
    """docs/testing.md's count of the policies in results/policies is the number of .pt files git tracks there."""
    said = re.search(r"`results/policies` holds (\d+) committed policies", TESTING)
    assert said, "docs/testing.md no longer gives the count of committed policies in the sentence this test reads"
    listed = run_child(["git", "ls-files", "-z", "results/policies/*.pt"], 60, cwd=ROOT)
    assert listed.returncode == 0, listed.stderr
    assert int(said[1]) == len(list(filter(None, listed.stdout.split("\0"))))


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


# An absolute folder of a home, a temp or a work area: /home/..., /Users/..., /root/..., /tmp/..., /var/tmp/...,
# /private/tmp/..., /work/..., /workspace/..., /scratch/... (the folder alone too, e.g. "copied to /tmp"), where
# nothing path-like or URL-like comes just before it (so https://host/tmp/..., ./tmp, $HOME/tmp, <dir>/work pass).
MACHINE_FOLDER = re.compile(r"(?<![\w.~/$}>])/(?:home|Users|root|(?:var/|private/)?tmp|work(?:space)?|scratch)"
                            r"(?![\w-]|\.\w)")


def test_no_committed_text_names_a_machines_home_temp_or_work_folder():
    """Committed text outside tests/ (every file `git ls-files` lists, binary files left out: a NUL byte in its first
    8 KiB) names no absolute home, temp or work folder of a machine: no /home/..., /Users/..., /root/..., /tmp/...,
    /var/tmp/..., /private/tmp/..., /work/..., /workspace/... or /scratch/..., nor such a folder alone. A note gives
    its paths relative to a folder it names (`$SWEEP/runs`, `$CHECKOUT`). Not flagged: system paths the code reads
    or writes (/proc/..., /sys/fs/cgroup, /dev/null, /usr/bin/env), URLs and relative paths (./tmp, $HOME/tmp).
    tests/ is left out: its fixtures and its own checks (this one) name such folders on purpose."""
    listed = run_child(["git", "ls-files", "-z"], 60, cwd=ROOT)
    assert listed.returncode == 0, listed.stderr
    found = []
    for name in filter(None, listed.stdout.split("\0")):
        path = ROOT / name
        if name.startswith("tests/") or not path.is_file():
            continue
        data = path.read_bytes()
        if b"\0" in data[:8192]:
            continue
        for number, line in enumerate(data.decode("utf-8", "replace").splitlines(), 1):
            if MACHINE_FOLDER.search(line):
                found.append(f"{name}:{number}: {line.strip()[:100]}")
    assert not found, f"{len(found)} committed lines name a machine's folder:\n" + "\n".join(found[:60])
