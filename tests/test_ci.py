""".ci/run: it runs the README's own install and test commands, and fails on a skip or xfail it does not expect."""
import importlib.util
import re
import sys

from algo_helpers import run_child
from conftest import ROOT

spec = importlib.util.spec_from_file_location("ci_outcomes", ROOT / ".ci" / "outcomes.py")
outcomes = importlib.util.module_from_spec(spec)
spec.loader.exec_module(outcomes)


def test_ci_runs_the_readmes_install_and_test_commands():
    """The README's "Tests" command, its install and its pytest run, is what .ci/run runs: a missing install step
    fails CI first."""
    readme, ci = (ROOT / "README.md").read_text(), (ROOT / ".ci" / "run").read_text()
    block = readme.split("## Tests", 1)[1].split("```bash\n", 1)[1]
    install, pytest_run = next(line for line in block.splitlines() if "pip install" in line).rsplit(" && ", 1)
    assert install in ci.splitlines() and "python -m pytest" in pytest_run
    assert any(line.split(" --junitxml")[0].endswith(pytest_run) for line in ci.splitlines())


def test_an_unexpected_skip_or_xfail_fails_ci_and_an_expected_one_does_not(tmp_path):
    """A junit report of an expected skip, an expected xfail, an unexpected skip (a missing package, say), an
    unexpected xfail and a pass: .ci/outcomes.py exits 1 naming the two unexpected ones, and only them."""
    (tmp_path / "test_outcomes.py").write_text(
        "import pytest\n"
        "def test_expected_skip():\n    pytest.skip(\"the fixture was made on X: this CPU's kind rounds otherwise\")\n"
        "def test_expected_xfail():\n    pytest.xfail('the portable mode does not reproduce here (X) 1 of 2 returns')\n"
        "@pytest.mark.skipif(True, reason='scipy is not installed')\ndef test_missing_package():\n    pass\n"
        "@pytest.mark.xfail(reason='flaky')\ndef test_unexpected_xfail():\n    assert False\n"
        "def test_pass():\n    pass\n")
    report = tmp_path / "report.xml"
    run_child([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p", "no:xdist", "--junitxml",
               str(report), str(tmp_path / "test_outcomes.py")], 60, cwd=tmp_path)
    assert sorted(name.rsplit("::", 1)[1] for name, _ in outcomes.unexpected(report)) == [
        "test_missing_package", "test_unexpected_xfail"]
    check = run_child([sys.executable, str(ROOT / ".ci" / "outcomes.py"), str(report)], 30)
    assert check.returncode == 1 and check.stderr.count("ci: unexpected skip: ") == 2
    assert "scipy is not installed" in check.stderr and "test_pass" not in check.stderr


def test_each_expected_outcome_names_the_test_file_whose_reason_it_matches():
    """Each pattern of .ci/outcomes.py's EXPECTED says which test file gives it, and that file's source holds the
    reason's literal start: a pattern left behind by a reworded or removed skip fails here."""
    for pattern, why in outcomes.EXPECTED.items():
        name = why.split(":", 1)[0]
        literal = re.split(r"\.\*|\$", pattern.lstrip("^"))[0].replace("\\", "")
        assert literal and literal in (ROOT / "tests" / f"{name}.py").read_text(), pattern


def test_ci_lints_the_project_with_pyflakes_and_pycodestyle_at_its_line_length_and_the_project_is_clean():
    """.ci/run runs ruff with the committed ruff.toml, which selects pyflakes (F) and pycodestyle's errors (E) at the
    line length the project keeps (120); the project passes it."""
    import tomllib
    config = tomllib.loads((ROOT / "ruff.toml").read_text())
    assert config["line-length"] == 120 and {"E", "F"} <= set(config["lint"]["select"])
    assert any(line.startswith("ruff check") for line in (ROOT / ".ci" / "run").read_text().splitlines())
    result = run_child([sys.executable, "-m", "ruff", "check", "--no-cache", "."], 120, cwd=ROOT)
    assert result.returncode == 0, result.stdout[-2000:]
