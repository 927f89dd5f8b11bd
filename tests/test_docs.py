"""The documentation against the code. Every `usfnav ...` command line in README.md, docs/*.md, deploy/README.md
and docs/results/reproduce.sh (fenced or in a code span) parses with the real parser of deploy/cli.py, parsed
only, never run; its `--set` keys are config keys; every `python bench/NAME.py` line uses options the script
has; and every config, benchmark, module, figure and test a page names exists."""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import io
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from common.training.config import FIELDS
from deploy.cli import build_parser

ROOT = Path(__file__).resolve().parent.parent
PAGES = sorted([ROOT / "README.md", ROOT / "deploy" / "README.md", *(ROOT / "docs").glob("*.md")])
# scripts the pages point to for reproducing their figures: every line is a command line
SCRIPTS = [ROOT / "docs" / "results" / "reproduce.sh"]
# where a command starts: the installed entry point or the module behind it
COMMAND_START = re.compile(r"(?:^|[\s`\"'(])(?:usfnav|python3? -m deploy\.cli)\s+-{0,2}[a-z]")
FENCE = re.compile(r"^\s*(```|~~~)")
INLINE_CODE = re.compile(r"(?<!`)`([^`\n]+(?:\n[^`\n]+)*?)`(?!`)")
# a placeholder of usage syntax or of a recipe: DIR, CKPT..., <run>, $RUN, "${OUT}", ...; my-agent is the
# agent docs/agents.md shows how to add
PLACEHOLDER = re.compile(r"^(?:[A-Z][A-Z0-9_]*(?:\.\.\.)?|<[^>]+>|.*\$.*|\.\.\.|my-agent)$")
SHELL_WORDS = re.compile(r"\$\{?[A-Za-z_]\w*(\[@\])?\}?")  # a shell variable, outside an option's value
# what a code span in prose may leave out: the required options of the command it names, an option's value
INCOMPLETE = ("the following arguments are required", "expected one argument", "one of the arguments")
ENV_ASSIGNMENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*=")
SHELL_OPERATORS = {"|", "||", "&&", ";", "&", "(", ")", "|&", "{", "}"}
# a redirection and its target: > log, 2>&1, >> "$out.log"
REDIRECTION = re.compile(r"(?<!\S)\d?(?:>>?|&>>?|<)(?:&\d+|\s*\S+)")
# a file of the tree a page names: deploy/configs/*.toml, bench/*.py, any module, test, doc or figure; paths
# under a placeholder (DIR/learner/zenoh.json5) or with a glob are not the tree's
MENTIONED_FILE = re.compile(
    r"(?<![\w/.$-])((?:common|actor|learner|deploy|bench|tests|docs|\.ci)/[\w/.-]+\.(?:py|toml|json5|yaml|md|sh|png|txt))"
    r"(?![\w*{])"
)
MENTIONED_TEST = re.compile(r"tests/(test_\w+\.py)::(\w+)")


@dataclasses.dataclass(frozen=True)
class DocCommand:
    page: Path
    line: int
    text: str
    argv: tuple[str, ...]
    inline: bool  # a code span in prose, which may name a command without its required options

    def where(self) -> str:
        return f"{_shown(self.page)}:{self.line}: {self.text!r}"


def _shown(page: Path) -> str:
    return str(page.relative_to(ROOT)) if page.is_relative_to(ROOT) else str(page)


def _fenced_lines(text: str) -> tuple[list[tuple[int, str]], list[tuple[int, str]]]:
    """(line number, text) of the lines inside fenced code blocks, continuations joined, and of the rest."""
    code: list[tuple[int, str]] = []
    prose: list[tuple[int, str]] = []
    in_fence = False
    pending: tuple[int, str] | None = None
    for number, line in enumerate(text.splitlines(), start=1):
        if FENCE.match(line):
            in_fence = not in_fence
            prose.append((number, ""))
            continue
        if not in_fence:
            prose.append((number, line))
            continue
        if pending is not None:
            line = pending[1] + " " + line.strip()
            number = pending[0]
        if line.rstrip().endswith("\\"):
            pending = (number, line.rstrip()[:-1].rstrip())
            continue
        pending = None
        code.append((number, re.sub(r"^\s*\$\s+", "", line)))
    return code, prose


def _inline_spans(prose: list[tuple[int, str]]) -> list[tuple[int, str]]:
    """Code spans of the prose (a span may wrap over lines within a paragraph), with their first line."""
    text = "\n".join(line for _, line in prose)
    starts = [0]
    for _, line in prose:
        starts.append(starts[-1] + len(line) + 1)
    spans = []
    for match in INLINE_CODE.finditer(text):
        line = prose[sum(1 for s in starts[1:] if s <= match.start())][0]
        spans.append((line, " ".join(match.group(1).split())))
    return spans


def _expand_usage(text: str) -> list[str]:
    """Concrete lines from usage syntax: `[A \\| B]` gives one line per alternative, other brackets drop,
    `{a,b}` and `a\\|b` take their first alternative."""
    text = text.replace("\\|", "|")
    text = re.sub(r"\{([^{},\s]+),[^{}\s]*\}", r"\1", text)
    group = re.search(r"\[([^\[\]]*)\]", text)
    if group is None:
        return [re.sub(r"(?<=\S)\|\S+", "", text)]
    alternatives = re.split(r"\s\|\s", group.group(1)) if re.search(r"\s\|\s", group.group(1)) else [group.group(1)]
    lines = []
    for alternative in alternatives:
        lines.extend(_expand_usage(text[: group.start()] + alternative + text[group.end() :]))
    return lines


def _segments(text: str) -> list[list[str]]:
    """The simple commands of one line of shell, as tokens: apart at pipes and && chains, redirections left out."""
    text = REDIRECTION.sub(" ", re.sub(r"<[^<>\s]+>", "PLACEHOLDER", text))
    lexer = shlex.shlex(text, posix=True, punctuation_chars=True)
    lexer.whitespace_split = True
    try:
        tokens = list(lexer)
    except ValueError:  # an unclosed quote: prose that only mentions a command
        tokens = text.split()
    segments: list[list[str]] = [[]]
    for token in tokens:
        if token in SHELL_OPERATORS:
            segments.append([])
        else:
            segments[-1].append(token)
    return segments


def _commands(text: str) -> list[list[str]]:
    """The argument lists after `usfnav` in one line of shell: env prefixes and `time` apart."""
    commands = []
    for segment in _segments(text):
        for start, token in enumerate(segment):
            if token == "usfnav" or (token == "deploy.cli" and segment[start - 1 : start] == ["-m"]):
                commands.append(segment[start + 1 :])
                break
            if not (ENV_ASSIGNMENT.match(token) or token in ("time", "exec", "python", "python3", "-m")):
                break
    return commands


def doc_commands(pages: list[Path]) -> list[DocCommand]:
    found = []
    for page in pages:
        for line, text, inline in _code(page):
            if not COMMAND_START.search(" " + text):
                continue
            for variant in _expand_usage(text):
                for argv in _commands(variant):
                    found.append(DocCommand(page, line, text, tuple(argv), inline))
    return found


def _code(page: Path) -> list[tuple[int, str, bool]]:
    """Every fenced line and code span of a page, or every line of a script, with its line number and
    whether it is a code span in prose."""
    if page.suffix == ".sh":  # the whole file is code; `sh -c '...'` bodies are read as commands too
        code, _ = _fenced_lines("```\n" + page.read_text())
        return [(line - 1, text.replace("'", " "), False) for line, text in code]
    code, prose = _fenced_lines(page.read_text())
    return [(line, text, False) for line, text in code] + [(line, text, True) for line, text in _inline_spans(prose)]


def bench_commands(pages: list[Path]) -> list[tuple[Path, int, str, str, list[str]]]:
    """(page, line, text, script, its arguments) of every `python bench/NAME.py ...` the pages show."""
    found = []
    for page in pages:
        for line, text, _ in _code(page):
            if "bench/" not in text:
                continue
            for segment in _segments(text):
                for index, token in enumerate(segment):
                    if re.fullmatch(r"bench/\w+\.py", token):
                        found.append((page, line, text, token, segment[index + 1 :]))
    return found


def bench_options(script: str) -> set[str]:
    """The options a bench script declares, with those of the bench modules it builds its parser from."""
    source = (ROOT / script).read_text()
    for module in re.findall(r"^from (\w+) import", source, flags=re.MULTILINE):
        if (ROOT / "bench" / f"{module}.py").exists():
            source += (ROOT / "bench" / f"{module}.py").read_text()
    options = set(re.findall(r'"(--[a-z][a-z0-9-]*)"', source)) | {"--help"}
    if "BooleanOptionalAction" in source:
        options |= {"--no-" + option[2:] for option in options}
    return options


@functools.cache
def usfnav_parser():
    """The parser of the `usfnav` command, built once: parsing leaves it as it was."""
    return build_parser()


def _subcommand_parsers(parser) -> dict | None:
    for action in parser._actions:
        if action.choices is not None and action.nargs == "A...":
            return action.choices
    return None


def _final_parser(argv: list[str]):
    """The parser of the innermost subcommand `argv` names, and the problem if it names an unknown one."""
    parser = usfnav_parser()
    for token in argv:
        choices = _subcommand_parsers(parser)
        if choices is None:
            break
        if token.startswith("-"):
            continue
        if token not in choices:
            return parser, f"unknown subcommand {token!r} (known: {', '.join(choices)})"
        parser = choices[token]
    return parser, None


def _placeholder_value(action) -> str | None:
    """A value the option accepts, for a placeholder in its place."""
    if action.choices:
        return str(next(iter(action.choices)))
    if action.type is int:
        return "1"
    if action.type is float:
        return "1.0"
    if getattr(action.type, "__name__", "") == "_size":
        return "300x400"
    return None


def check_command(argv: list[str], inline: bool) -> str | None:
    """What is wrong with `usfnav ARGV` as the real parser reads it, or None."""
    parser, problem = _final_parser(argv)
    if problem:
        return problem
    options = parser._option_string_actions
    concrete = []
    for index, token in enumerate(argv):
        flag = token.split("=", 1)[0]
        if flag.startswith("-") and not re.fullmatch(r"-\d.*", flag):
            if flag not in options:
                return f"unknown option {flag} (known: {', '.join(sorted(options))})"
        previous = options.get(argv[index - 1]) if index else None
        takes_value = previous is not None and previous.nargs is None
        if takes_value and PLACEHOLDER.match(token):
            token = _placeholder_value(previous) or token
        elif token in ("...", "…"):  # "and so on" in usage syntax
            continue
        elif not takes_value and SHELL_WORDS.fullmatch(token):  # a script's optional flags: zero or more words
            continue
        concrete.append(token)
    for key in _override_keys(concrete):
        if key not in FIELDS:
            return f"--set {key}: not a config key (common/training/config.py)"
    errors = io.StringIO()
    try:
        with contextlib.redirect_stderr(errors), contextlib.redirect_stdout(io.StringIO()):
            usfnav_parser().parse_args(concrete)
    except SystemExit as exit_:
        message = errors.getvalue().strip().splitlines()[-1:] or [f"exit {exit_.code}"]
        if exit_.code == 0:  # --help
            return None
        if inline and any(words in message[0] for words in INCOMPLETE):
            return None
        return message[0]
    return None


def _override_keys(argv: list[str]) -> list[str]:
    """The config keys that `--set KEY=VALUE` and a study's `--point "KEY=VALUE,..."` name."""
    keys = []
    for option, value in zip(argv, argv[1:]):
        if option in ("--set", "--point"):
            keys += [item.split("=", 1)[0] for item in value.split(",") if "=" in item]
    return [key for key in keys if not PLACEHOLDER.match(key)]


def wrong_bench_options(pages: list[Path]) -> list[str]:
    """Options a bench script does not have, and overrides of keys the config does not have."""
    wrong = []
    for page, line, text, script, argv in bench_commands(pages):
        if (ROOT / script).exists():  # else missing_names reports it
            options = {token.split("=", 1)[0] for token in argv if token.startswith("--")}
            unknown = sorted(options - bench_options(script))
            unknown += [f"config key {key}" for key in _override_keys(argv) if key not in FIELDS]
            if unknown:
                wrong.append(f"{_shown(page)}:{line}: {text!r}: {script}: unknown {', '.join(unknown)}")
    return wrong


def missing_names(page: Path) -> list[str]:
    """The files and tests `page` names that the tree does not hold, each with its line."""
    missing = []
    for number, line in enumerate(page.read_text().splitlines(), start=1):
        for name in MENTIONED_FILE.findall(line):
            if not ((ROOT / name).exists() or (page.parent / name).exists() or re.search(r"[A-Z]{3,}", name)):
                missing.append(f"{_shown(page)}:{number}: {name}")
        for module, test in MENTIONED_TEST.findall(line):
            test_file = ROOT / "tests" / module
            if not (test_file.exists() and re.search(rf"def {test}\(", test_file.read_text())):
                missing.append(f"{_shown(page)}:{number}: tests/{module}::{test}")
    return missing


DOC_COMMANDS = doc_commands(PAGES + SCRIPTS)


def test_the_pages_hold_usfnav_command_lines_to_check():
    assert len(DOC_COMMANDS) > 100
    assert {c.page.name for c in DOC_COMMANDS} >= {"README.md", "agents.md", "results.md", "reproduce.sh"}


@pytest.mark.parametrize("command", DOC_COMMANDS, ids=lambda c: f"{_shown(c.page)}:{c.line}")
def test_every_documented_command_line_parses(command: DocCommand):
    problem = check_command(list(command.argv), command.inline)
    assert problem is None, f"{command.where()}: {problem}"


def test_every_benchmark_command_line_uses_options_its_script_has():
    assert len(bench_commands(PAGES + SCRIPTS)) > 20
    wrong = wrong_bench_options(PAGES + SCRIPTS)
    assert not wrong, "\n".join(wrong)


@pytest.mark.parametrize("script", ["learner_capacity.py", "gradient_sum.py"])
def test_a_benchmark_given_a_scene_folder_that_does_not_exist_says_how_to_build_it_and_measures_nothing(
    script: str, tmp_path: Path
):
    missing = tmp_path / "thesis"  # a documented figure's folder, not yet built on this machine
    result = subprocess.run(
        [sys.executable, str(ROOT / "bench" / script), "--scenes", str(missing)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2, result.stdout + result.stderr
    assert "usfnav scenes build --preset thesis" in result.stderr and not result.stdout
    assert not missing.exists()


@pytest.mark.parametrize("page", PAGES, ids=_shown)
def test_every_file_and_test_a_page_names_exists(page: Path):
    missing = missing_names(page)
    assert not missing, "named but not in the tree:\n" + "\n".join(missing)


def test_a_page_with_broken_lines_fails_with_its_file_line_and_command(tmp_path):
    page = tmp_path / "page.md"
    page.write_text(
        "Train with `usfnav train --agent zhu --scenes s --envs 16`.\n\n"
        "```bash\n"
        "MUJOCO_GL=egl usfnav launch --scenes s \\\n"
        "    --set actor_env=16 | tee log\n"
        "python bench/time_to_learn.py --scenes s --budget 3 --set dashbord=false\n"
        "```\n\n"
        "See deploy/configs/gone.toml and `tests/test_cli.py::test_nothing`.\n"
    )
    problems = [f"{c.where()}: {check_command(list(c.argv), c.inline)}" for c in doc_commands([page])]
    assert len(problems) == 2
    assert problems[0] == (
        f"{page}:4: 'MUJOCO_GL=egl usfnav launch --scenes s --set actor_env=16 | tee log': "
        "--set actor_env: not a config key (common/training/config.py)"
    )
    assert problems[1].startswith(
        f"{page}:1: 'usfnav train --agent zhu --scenes s --envs 16': unknown option --envs (known: --agent, "
    )
    assert wrong_bench_options([page]) == [
        f"{page}:6: 'python bench/time_to_learn.py --scenes s --budget 3 --set dashbord=false': "
        "bench/time_to_learn.py: unknown --budget, config key dashbord"
    ]
    assert missing_names(page) == [
        f"{page}:9: deploy/configs/gone.toml",
        f"{page}:9: tests/test_cli.py::test_nothing",
    ]


@pytest.mark.parametrize(
    "line, inline, problem",
    [
        ("usfnav trian --agent zhu --scenes s", False, "unknown subcommand 'trian'"),
        ("usfnav train --agent zhu --scenes s --envs 16", False, "unknown option --envs"),
        ("usfnav train --agent zhu --scenes s --set actor_env=16", False, "--set actor_env: not a config key"),
        ("usfnav train --agent nobody --scenes s", False, "invalid choice: 'nobody'"),
        ("usfnav train --agent zhu", False, "the following arguments are required: --scenes"),
    ],
)
def test_a_broken_command_line_is_reported(line: str, inline: bool, problem: str):
    (argv,) = _commands(line)
    assert problem in (check_command(argv, inline) or "")


def test_usage_syntax_shell_chains_and_placeholders_become_commands():
    lines = _expand_usage("usfnav train --agent NAME --scenes DIR [--frames F \\| --minutes M] [--out RUN]")
    assert [_commands(line) for line in lines] == [
        [["train", "--agent", "NAME", "--scenes", "DIR", "--frames", "F", "--out", "RUN"]],
        [["train", "--agent", "NAME", "--scenes", "DIR", "--minutes", "M", "--out", "RUN"]],
    ]
    assert _commands("MUJOCO_GL=egl usfnav demo --out <run> 2>&1 | tee log && usfnav plot x") == [
        ["demo", "--out", "PLACEHOLDER"],
        ["plot", "x"],
    ]
    assert all(check_command(argv, inline=False) is None for line in lines for argv in _commands(line))
