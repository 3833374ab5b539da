"""The user-facing documents say what the code does: the README's two commands are the ones CI
runs, its command list names every subcommand, the files the --help examples name ship, and the
README and kernels/README.md carry no lab diary (commit hashes, dates; measurements live in
docs/benchmarks.md)."""

import re
import tomllib
from pathlib import Path

from racon_warp import cli

ROOT = Path(__file__).resolve().parents[2]
README = ROOT / "README.md"
HASH = re.compile(r"\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}\b")
DATE = re.compile(r"\b20\d\d-[01]\d\b")


def _two_commands() -> list[str]:
    text = README.read_text()
    block = text.split("## Two commands", 1)[1].split("```bash\n", 1)[1].split("```", 1)[0]
    return [line for line in block.splitlines() if line.strip()]


def _subcommands(parser, path=()):
    for action in parser._actions:
        if action.choices and hasattr(action, "_name_parser_map"):
            for name, sub in action._name_parser_map.items():
                children = list(_subcommands(sub, (*path, name)))
                yield from children or [((*path, name), sub)]


def test_readme_is_short_and_keeps_no_diary():
    lines = README.read_text().splitlines()
    assert len(lines) <= 220, f"README.md has {len(lines)} lines"
    for doc in (README, ROOT / "kernels" / "README.md"):
        for k, line in enumerate(doc.read_text().splitlines(), 1):
            assert not HASH.search(line) and not DATE.search(line), f"{doc.relative_to(ROOT)}:{k}: {line}"


def test_ci_runs_the_readme_test_command_verbatim():
    install, tests = _two_commands()
    assert "pip install -e ." in install and "pytest" in tests
    assert "pip install -e '.[test]'" in tests  # the test extra: pytest and hypothesis
    assert tests in (ROOT / ".ci" / "run").read_text().splitlines()


def test_test_tools_are_an_extra_not_a_dependency():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    names = lambda reqs: {re.split(r"[<>=!~\[ ;]", r, maxsplit=1)[0].lower() for r in reqs}  # noqa: E731
    assert {"pytest", "hypothesis"} <= names(project["optional-dependencies"]["test"])
    assert not {"pytest", "hypothesis"} & names(project["dependencies"])


def test_readme_lists_every_subcommand():
    text = README.read_text()
    paths = [path for path, _ in _subcommands(cli.build_parser())]
    assert ("export", "checkpoint") in paths
    missing = [" ".join(p) for p in paths if f"racon {' '.join(p)}" not in text]
    assert not missing, f"README.md's command list lacks: {missing}"


def test_help_examples_name_shipped_scripts():
    helps = [cli.build_parser().format_help()] + [sub.format_help() for _, sub in _subcommands(cli.build_parser())]
    named = {m for h in helps for m in re.findall(r"--script (\S+\.(?:json|ya?ml))", h)}
    assert named == {"examples/demo.json"}, named
    assert (ROOT / "examples" / "demo.json").is_file()
