"""python .ci/outcomes.py REPORT.xml: fail (exit 1) on any skip or expected failure that CI does not expect.

A skip in CI is a check that did not run: green must not hide one. REPORT.xml is pytest's junit report (--junitxml);
each skipped or xfailed test's reason must match one of EXPECTED, each named with why it is expected on some
machines. Anything else is listed, one line each, and CI fails."""
import re
import sys
import xml.etree.ElementTree as ET

EXPECTED = {  # a reason's pattern: why CI may see it
    r"^the fixture was made on .*: this CPU's kind rounds otherwise$":
        "test_digits: its fixture is exact on the CPU kind that made it; other kinds round otherwise",
    r"^made on another CPU kind or stack: ":
        "test_policies: a run's logged return is exact only on the CPU kind and stack that made it (the portable "
        "check runs everywhere)",
    r"^the portable mode does not reproduce here ":
        "test_policies: the portable mode, not yet reproduced on this CPU kind, differs here (an xfail naming the "
        "kinds: the mode's own finding, reported)",
}


def unexpected(report):
    """(test, reason) of each skipped or xfailed test of the report whose reason no pattern of EXPECTED matches."""
    found = []
    for case in ET.parse(report).iter("testcase"):
        for node in case.findall("skipped"):
            reason = re.sub(r"^(Skipped|XFailed|xfail): ?", "", node.get("message", "")).strip()
            if not any(re.search(pattern, reason) for pattern in EXPECTED):
                found.append((f"{case.get('classname')}::{case.get('name')}", reason))
    return found


if __name__ == "__main__":
    bad = unexpected(sys.argv[1])
    for test, reason in bad:
        print(f"ci: unexpected skip: {test}: {reason}", file=sys.stderr)
    sys.exit(1 if bad else 0)
