"""Every command the documentation shows is one that a test (or CI) runs; every page is in the nav.

The documentation is README.md and the pages under docs/. Each fenced ``bash``/``sh``/``shell``/
``console`` block is parsed into commands (``\\`` continuations joined, ``&&``/``;``/``|`` split,
comments, ``VAR=value`` prefixes, ``sudo``/``nice``/``timeout`` wrappers dropped). A command is tested
when one of these holds:

- ``.ci/run`` runs it as written (``make test``, ``make docs``, ...);
- its block is preceded by ``<!-- tested-by: tests/x.py::test_y, ... -->`` and one of the tests named
  runs it: the test exists, and its source (the function and its module's non-test code) holds, as
  string literals, the command's program, subcommand and every ``--option`` it shows. A ``make T``
  command stands for its recipe in the Makefile, so the test must run what the recipe runs. A
  tested-by entry may also be a script that CI runs (``deploy/compose/e2e.sh``: ``.ci/run`` runs it
  through a make target), which must hold the same words;
- its block is preceded by ``<!-- human-only: REASON -->``: only a person can run it (a hosted LLM
  with a real key, a cluster). The reason is required and such commands are few (`MAX_HUMAN_ONLY`).

A fence with no language is refused (``text`` marks output), so no command hides in an untyped block.
This test reads files only; ``tests/integration/test_docs_site.py`` builds the site.
"""

from __future__ import annotations

import ast
import re
import shlex
from collections.abc import Iterator
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path

import pytest
import yaml

from tests.contract import architecture
from tests.helpers import REPO

DOCS = REPO / "docs"
README = REPO / "README.md"
MKDOCS = REPO / "mkdocs.yml"
MAKEFILE = REPO / "Makefile"
CI = REPO / ".ci" / "run"
README_MAX_LINES = 250
MAX_HUMAN_ONLY = 15  # commands only a person can run (a cluster, a hosted key); raise it only with a reason
# 13 -> 15: the ROS 2 machine's side of docs/ros2.md (`ros2 topic list`, `ros2 topic echo`): no ROS 2 here

SHELL = {"bash", "sh", "shell", "console"}
WRAPPERS = {"sudo", "nice", "timeout", "exec"}  # `nice -n 10 X`, `timeout 900 X`: the command is X
NOT_COMMANDS = {"export", "cd", "source", "."}  # shell builtins that set up the next line
FENCE = re.compile(r"^(?P<indent>\s*)(?P<fence>`{3,}|~{3,})\s*(?P<info>[^`\s]*)")
ANNOTATION = re.compile(r"<!--\s*(?P<kind>tested-by|human-only):\s*(?P<value>.*?)\s*-->")
ENV_ASSIGNMENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*=")


# ---------------------------------------------------------------------------------------- parsing


@dataclass(frozen=True)
class Block:
    path: Path
    line: int  # of the opening fence, 1-based
    info: str
    body: tuple[str, ...]
    annotation: tuple[str, str] | None  # (kind, value) of the comment just before the fence

    @property
    def where(self) -> str:
        path = self.path.relative_to(REPO).as_posix() if self.path.is_relative_to(REPO) else self.path.name
        return f"{path}:{self.line}"


@dataclass(frozen=True)
class Command:
    block: Block
    text: str  # the simple command as written, wrappers and env assignments dropped
    program: str  # crossllm | make | python -m M | python FILE | docker | kubectl | ...
    words: tuple[str, ...]  # what a test must hold: subcommand(s) and --options


def doc_files() -> list[Path]:
    return [README, *sorted(DOCS.rglob("*.md"))]


def fenced_blocks(path: Path) -> Iterator[Block]:
    lines = path.read_text(encoding="utf-8").splitlines()
    i = 0
    while i < len(lines):
        match = FENCE.match(lines[i])
        if not match:
            i += 1
            continue
        fence, start = match["fence"], i
        annotation = None
        before = start - 1
        while before >= 0 and not lines[before].strip():
            before -= 1
        if before >= 0 and (found := ANNOTATION.search(lines[before])):
            annotation = (found["kind"], found["value"])
        body: list[str] = []
        i += 1
        while i < len(lines) and not lines[i].strip().startswith(fence):
            body.append(lines[i])
            i += 1
        yield Block(path, start + 1, match["info"].lower(), tuple(body), annotation)
        i += 1


def command_lines(block: Block) -> list[str]:
    """The block's command lines, continuations joined; a console block's are those after `$ `."""
    out: list[str] = []
    pending = ""
    for raw in block.body:
        line = raw.strip()
        if block.info == "console" and not pending:
            if not line.startswith("$ "):
                continue
            line = line[2:]
        if line.endswith("\\"):
            pending += line[:-1] + " "
            continue
        line, pending = pending + line, ""
        if line and not line.startswith("#"):
            out.append(line)
    return out


def simple_commands(line: str) -> list[list[str]]:
    """`a x && b | c; d > f` -> [[a, x], [b], [c], [d]] (comments and redirections dropped)."""
    lexer = shlex.shlex(line, posix=True, punctuation_chars=";&|<>")
    lexer.whitespace_split = True
    lexer.commenters = "#"
    out: list[list[str]] = [[]]
    skip_next = False
    for token in lexer:
        if skip_next:
            skip_next = False
        elif token in {"&&", "||", ";", "|", "&"}:
            out.append([])
        elif token in {">", ">>", "<", "2>", "2>&1"}:
            skip_next = True
        else:
            out[-1].append(token)
    return [c for c in out if c]


def _unwrap(tokens: list[str]) -> list[str]:
    while tokens:
        if ENV_ASSIGNMENT.match(tokens[0]):
            tokens = tokens[1:]
        elif tokens[0] in WRAPPERS:
            tokens = tokens[1:]
            while tokens and (tokens[0].startswith("-") or tokens[0].isdigit()):
                tokens = tokens[2:] if tokens[0] == "-n" else tokens[1:]
        else:
            return tokens
    return tokens


def _options(tokens: list[str]) -> list[str]:
    return [t.split("=", 1)[0] for t in tokens if t.startswith("--") and len(t) > 2]


def _positionals(tokens: list[str]) -> list[str]:
    """The words that are neither options nor (a guess) the value of the `--option` before them."""
    out = []
    for before, token in zip(["", *tokens], tokens, strict=False):
        if not token.startswith("-") and not (before.startswith("--") and "=" not in before):
            out.append(token)
    return out


def parse_command(block: Block, tokens: list[str]) -> Command | None:
    tokens = _unwrap(tokens)
    if not tokens or tokens[0] in NOT_COMMANDS:
        return None
    text = shlex.join(tokens)
    head = tokens[0].rsplit("/", 1)[-1]
    rest = tokens[1:]
    if head in {"python", "python3"} and rest[:1] == ["-m"] and len(rest) > 1:
        module, rest = rest[1], rest[2:]
        if module == "crossllm":
            head = "crossllm"
        else:
            return Command(block, text, f"python -m {module}", (module, *_options(rest)))
    elif head in {"python", "python3"} and rest:
        return Command(block, text, f"python {rest[0]}", (rest[0], *_options(rest[1:])))
    if head == "crossllm":
        sub = _positionals(rest)[:1]
        if sub and sub[0] in {"serve", "secure"}:  # `crossllm serve world`: the role is part of it
            sub = _positionals(rest)[:2]
        return Command(block, text, "crossllm", (*sub, *_options(rest)))
    if head == "make":
        return Command(block, text, "make", tuple(_positionals(rest)))
    if head in {"docker", "docker-compose", "podman"}:
        words = [w for w in _positionals(rest)[:2] if w != "compose"]
        return Command(block, text, "docker compose", (*words[:1], *_options(rest)))
    return Command(block, text, head, (*_positionals(rest)[:1], *_options(rest)))


def doc_commands(paths: list[Path] | None = None) -> list[Command]:
    out = []
    for path in paths if paths is not None else doc_files():
        for block in fenced_blocks(path):
            if block.info not in SHELL:
                continue
            for line in command_lines(block):
                for tokens in simple_commands(line):
                    if (command := parse_command(block, tokens)) is not None:
                        out.append(command)
    return out


# ---------------------------------------------------------------------------------------- what runs them


@cache
def make_recipes() -> dict[str, list[str]]:
    """Makefile target -> its recipe lines, continuations joined, `$(VENV)/bin/` and `$(PY)` resolved."""
    recipes: dict[str, list[str]] = {}
    target = None
    lines = MAKEFILE.read_text(encoding="utf-8").splitlines()
    joined: list[str] = []
    for line in lines:
        if joined and joined[-1].endswith("\\"):
            joined[-1] = joined[-1][:-1] + " " + line.strip()
        else:
            joined.append(line)
    for line in joined:
        if line.startswith("\t") and target is not None:
            recipe = line.strip().lstrip("@")
            recipe = recipe.replace("$(VENV)/bin/", "").replace("$(PY)", "python")
            recipes[target].append(re.sub(r"\$+[({][^)}]*[)}]", "X", recipe))
        elif (m := re.match(r"^([a-z][a-z0-9-]*):(?!=)", line)) is not None:
            target = m[1]
            recipes[target] = []
        elif line.strip() and not line.startswith("#"):
            target = None
    return recipes


@cache
def ci_commands() -> frozenset[str]:
    """What `.ci/run` runs, each simple command as `shlex.join` writes it."""
    out = set()
    for line in CI.read_text(encoding="utf-8").splitlines():
        for tokens in simple_commands(line):
            out.add(shlex.join(_unwrap(tokens)))
    return frozenset(out)


def ci_reaches(path: str) -> bool:
    """`.ci/run` runs the script, itself or through one of the make targets it runs."""
    if any(path in c for c in ci_commands()):
        return True
    targets = {c.split()[1] for c in ci_commands() if c.startswith("make ") and len(c.split()) > 1}
    return any(path in line for t in targets for line in make_recipes().get(t, []))


def _strings(nodes: list[ast.AST]) -> set[str]:
    """Every string literal below the nodes, whole and split on whitespace and `=`."""
    out: set[str] = set()
    for node in nodes:
        for sub in ast.walk(node):
            if isinstance(sub, ast.Constant) and isinstance(sub.value, str):
                out.add(sub.value)
                for word in sub.value.split():
                    out.update({word, word.split("=", 1)[0], word.strip("`'\"(),")})
    return out


@cache
def words_of(ref: str) -> frozenset[str] | None:
    """The words a tested-by entry holds; None if it names no test (or no script CI runs)."""
    path, _, name = ref.partition("::")
    file = REPO / path
    if not file.is_file():
        return None
    if not name:  # a script that CI runs
        if not ci_reaches(path):
            return None
        text = file.read_text(encoding="utf-8")
        return frozenset(w.strip("\"'`();") for w in re.split(r"[\s=]+", text) if w)
    tree = ast.parse(file.read_text(encoding="utf-8"))
    tests = [n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef)]
    target = [n for n in tests if n.name == name]
    if not target:
        return None
    return frozenset(_strings([*target, *_module_code(tree)]))


def _module_code(tree: ast.Module, seen: frozenset[str] = frozenset()) -> list[ast.AST]:
    """A test module's code outside its tests, with that of the test modules it imports from
    (`from tests.helpers import TINY_FLAGS`: the flags a test passes can live there)."""
    code: list[ast.AST] = []
    for node in tree.body:
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and node.name.startswith("test"):
            continue
        code.append(node)
        if (
            isinstance(node, ast.ImportFrom)
            and (node.module or "").startswith("tests.")
            and node.module not in seen
        ):
            source = REPO / Path(*node.module.split(".")).with_suffix(".py")
            if source.is_file():
                imported = ast.parse(source.read_text(encoding="utf-8"))
                code += _module_code(imported, seen | {node.module})
    return code


def required_words(command: Command) -> list[tuple[str, ...]]:
    """What a test must hold for the command, one tuple per alternative: `crossllm serve ROLE` is
    also `python -m services.ROLE` (what it executes); `make T` is its recipe's commands, or the
    literal `make T` of a test that runs the recipe (tests/integration/test_docs_commands.py)."""
    if command.program != "make":
        program = {"crossllm": (), "docker compose": ("compose",)}.get(command.program, ())
        out = [(*program, *command.words)]
        if command.program == "crossllm" and command.words[:1] == ("serve",) and len(command.words) > 1:
            out.append((f"services.{command.words[1].replace('-', '_')}", *command.words[2:]))
        return out
    (target, *_) = command.words or ("",)
    out = [(f"make {target}",)]
    for line in make_recipes().get(target, []):
        for tokens in simple_commands(line):
            if (parsed := parse_command(command.block, tokens)) is not None and parsed.program != "make":
                out.append(required_words(parsed)[0])
    return out


def covered_by(command: Command, ref: str) -> bool:
    words = words_of(ref)
    if words is None:
        return False
    return any(all(w in words or w == "X" for w in alt) for alt in required_words(command))


def ci_runs(command: Command) -> bool:
    text = command.text.replace(".venv/bin/", "")
    return text in ci_commands() or command.text in ci_commands()


@dataclass
class Verdicts:
    ci: list[Command] = field(default_factory=list)
    tested: list[Command] = field(default_factory=list)
    human: list[Command] = field(default_factory=list)
    failures: list[str] = field(default_factory=list)


SELF = "tests/contract/test_docs.py"  # holds every word in its samples, and runs nothing


def judge(commands: list[Command], allow_self: bool = False) -> Verdicts:
    out = Verdicts()
    for command in commands:
        kind, value = command.block.annotation or ("", "")
        where = f"{command.block.where}: {command.text}"
        if command.program == "make" and command.words and command.words[0] not in make_recipes():
            out.failures.append(f"{where}: the Makefile has no target {command.words[0]!r}")
        elif ci_runs(command):
            out.ci.append(command)
        elif kind == "human-only":
            if value:
                out.human.append(command)
            else:
                out.failures.append(f"{where}: human-only needs a reason")
        elif kind == "tested-by":
            refs = [r.strip() for r in value.split(",") if r.strip()]
            missing = [r for r in refs if words_of(r) is None]
            if not allow_self and any(r.startswith(SELF) for r in refs):
                out.failures.append(f"{where}: {SELF} runs no command; name the test that does")
            elif missing:
                out.failures.append(f"{where}: tested-by names no such test (or script CI runs): {missing}")
            elif any(covered_by(command, r) for r in refs):
                out.tested.append(command)
            else:
                need = required_words(command)
                out.failures.append(f"{where}: none of {refs} holds all of {need}")
        else:
            out.failures.append(f"{where}: not run by CI and its block has no tested-by/human-only comment")
    return out


# ---------------------------------------------------------------------------------------- the rules


def test_every_command_in_the_docs_is_run_by_a_test_or_marked_human_only() -> None:
    verdicts = judge(doc_commands())
    assert not verdicts.failures, "\n".join(verdicts.failures)
    assert len(verdicts.ci) + len(verdicts.tested) > 50, "the docs show fewer commands than they did"
    assert len(verdicts.human) <= MAX_HUMAN_ONLY, [c.text for c in verdicts.human]


def test_every_fence_names_its_language() -> None:
    untyped = [b.where for path in doc_files() for b in fenced_blocks(path) if not b.info]
    assert not untyped, f"fenced blocks without a language (use text for output): {untyped}"


def test_the_readme_is_a_few_screens() -> None:
    lines = README.read_text(encoding="utf-8").count("\n")
    assert lines <= README_MAX_LINES, f"README.md has {lines} lines; move the detail into docs/"


def _nav_pages(nav: object) -> Iterator[str]:
    if isinstance(nav, str):
        yield nav
    elif isinstance(nav, list):
        for item in nav:
            yield from _nav_pages(item)
    elif isinstance(nav, dict):
        for value in nav.values():
            yield from _nav_pages(value)


def _mkdocs_config() -> dict[str, object]:
    text = MKDOCS.read_text(encoding="utf-8")
    config = yaml.safe_load(re.sub(r"!!python/name:\S+", "python-name", text))  # a tag is data here
    assert isinstance(config, dict)
    return config


def test_the_nav_lists_every_page_and_strict_validation_is_on() -> None:
    config = _mkdocs_config()
    pages = {p.relative_to(DOCS).as_posix() for p in DOCS.rglob("*.md")}
    nav = set(_nav_pages(config["nav"]))
    assert pages == {p for p in nav if not p.startswith("http")}, pages ^ nav
    validation = config["validation"]
    every = {"nav": ("omitted_files", "not_found", "absolute_links"),
             "links": ("not_found", "anchors", "absolute_links", "unrecognized_links")}  # fmt: skip
    expected = {group: dict.fromkeys(names, "warn") for group, names in every.items()}
    assert validation == expected, "mkdocs build --strict fails on warnings only: every check must warn"


def test_the_architecture_pictures_are_generated_from_the_code() -> None:
    page = (REPO / architecture.PAGE).read_text(encoding="utf-8")
    stale = f"the layer picture, the package map or the services picture in {architecture.PAGE} is stale"
    assert architecture.with_sections(page) == page, f"{stale}: run `{architecture.REGENERATE}`"


def test_the_layer_picture_points_down_only() -> None:
    # the layering test forbids each of these imports; the picture shows the same rule
    counts = architecture.layer_arrows()
    assert not architecture.upward(counts), architecture.upward(counts)
    assert counts[("crossllm", "services")] > 0 and counts[("services", "shared")] > 0
    assert "flowchart TB" in architecture.layer_diagram()


def test_the_readme_links_into_docs_only_to_pages_that_exist() -> None:
    text = README.read_text(encoding="utf-8")
    targets = re.findall(r"\]\((docs/[^)#\s]+)", text)
    assert targets, "the README links into docs/"
    missing = [t for t in targets if not (REPO / t).exists()]
    assert not missing, missing


# ---------------------------------------------------------------------------------------- the checker itself

SAMPLE_DOC = """
<!-- tested-by: tests/contract/test_docs.py::test_the_checker_parses_commands -->

```bash
.venv/bin/crossllm run --config C4 --seed=7 --out runs/x   # a comment
CROSSLLM_ROBOTS=5 docker compose --profile scale up -d \\
    --scale robot=2 && docker compose wait metrics
nice -n 10 python -m bench.tls > out.txt
export X=1
make chaos
```

```console
$ crossllm serve world --run-id r
output line
```
"""


def test_the_checker_parses_commands(tmp_path: Path) -> None:
    # the words below are what this test holds for the sample's first block
    doc = tmp_path / "page.md"
    doc.write_text(SAMPLE_DOC)
    commands = doc_commands([doc])
    assert [(c.program, c.words) for c in commands] == [
        ("crossllm", ("run", "--config", "--seed", "--out")),
        ("docker compose", ("up", "--profile", "--scale")),
        ("docker compose", ("wait",)),
        ("python -m bench.tls", ("bench.tls",)),
        ("make", ("chaos",)),
        ("crossllm", ("serve", "world", "--run-id")),
    ]
    assert commands[0].block.annotation == ("tested-by", f"{SELF}::test_the_checker_parses_commands")
    assert commands[-1].block.annotation is None
    chaos = ("crossllm.testing.nemesis", "--faults", "--seed", "--out")  # the Makefile's recipe
    assert required_words(commands[4]) == [("make chaos",), chaos]
    assert required_words(commands[-1]) == [("serve", "world", "--run-id"), ("services.world", "--run-id")]


def test_the_checker_refuses_what_no_test_runs(tmp_path: Path) -> None:
    doc = tmp_path / "page.md"
    me = "tests/contract/test_docs.py::test_the_checker_refuses_what_no_test_runs"
    flag = "--" + "-".join(["no", "such", "flag"])  # built, so that no literal of this test holds it
    doc.write_text(
        f"<!-- tested-by: {me} -->\n```bash\ncrossllm run --config C4 {flag}\n```\n"
        "```sh\ncrossllm presets\n```\n"
        "<!-- human-only: -->\n```bash\ncrossllm run --config C4\n```\n"
        "<!-- tested-by: tests/nowhere.py::test_x -->\n```bash\ncrossllm presets\n```\n"
        "<!-- human-only: a hosted endpoint and a real key -->\n```bash\ncrossllm run --config C4\n```\n"
        "```bash\nmake no-such-target\n```\n"
        "```bash\nmake test\n```\n"
    )
    verdicts = judge(doc_commands([doc]), allow_self=True)
    assert len(verdicts.failures) == 5, verdicts.failures
    assert f"holds all of [('run', '--config', '{flag}')]" in verdicts.failures[0]
    assert "no tested-by/human-only comment" in verdicts.failures[1]
    assert "needs a reason" in verdicts.failures[2]
    assert "no such test" in verdicts.failures[3]
    assert "no target 'no-such-target'" in verdicts.failures[4]
    assert [c.text for c in verdicts.human] == ["crossllm run --config C4"]
    assert [c.text for c in verdicts.ci] == ["make test"]
    # without the built flag this test would run the command: it holds "run" and "--config"
    assert covered_by(parse_command(verdicts.human[0].block, ["crossllm", "run", "--config", "C4"]), me)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("line", "expected"),
    [
        ("a x && b | c; d > f", [["a", "x"], ["b"], ["c"], ["d"]]),
        ("a 'q # not a comment' # a comment", [["a", "q # not a comment"]]),
        (
            "sudo nice -n 19 X=1 crossllm presets",
            [["sudo", "nice", "-n", "19", "X=1", "crossllm", "presets"]],
        ),
    ],
)
def test_simple_commands(line: str, expected: list[list[str]]) -> None:
    assert simple_commands(line) == expected
    wrapped = simple_commands("sudo nice -n 19 timeout 900 X=1 crossllm presets")[0]
    assert _unwrap(wrapped) == ["crossllm", "presets"]
