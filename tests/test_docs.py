"""The docs: generated pages up to date, every flag the prose names real, relative links resolving,
a short README whose python examples run, and no figure at the repository root."""

import ast
import dataclasses
import importlib.util
import re
import shutil
import subprocess
import sys
import typing
from functools import cache
from pathlib import Path
from urllib.parse import unquote

import pytest
from _scripts import ROOT, load_script

README = ROOT / "README.md"
DOCS = ROOT / "docs"
README_MAX_LINES = 250
PYTHON_LANGS = {"python", "py", "python3", "pycon"}
PLACEHOLDER_RUN = "runs/<run>"  # the README's stand-in for a run folder
ANY_SCRIPT = "algos/*_lora.py, benchmarks/*.py, docs/generate.py"

FENCE = re.compile(r"^\s*(`{3,}|~{3,})\s*([\w+-]*)")
FLAG = re.compile(r"(?<![\w-])--[A-Za-z][\w-]*")
SCRIPT = re.compile(r"(?<![\w/.-])((?:\./)?(?:[\w.-]+/)*[\w-]+\.py)\b")
CODE_SPAN = re.compile(r"(`+)(.+?)\1", re.S)
LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?[^)]*\)")
REFERENCE = re.compile(r"^ {0,3}\[[^\]]+\]:\s*<?([^\s>]+)", re.M)
HTML_LINK = re.compile(r"<(?:img|a|source)\b[^>]*?\b(?:src|href)=[\"']([^\"']+)", re.I)
HTML_COMMENT = re.compile(r"<!--.*?-->", re.S)


def load_generator():
    if "docs_generate" not in sys.modules:
        spec = importlib.util.spec_from_file_location("docs_generate", DOCS / "generate.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules["docs_generate"] = module
        spec.loader.exec_module(module)
    return sys.modules["docs_generate"]


def markdown_files(hand_written_only: bool = False) -> list[Path]:
    files = [README, *sorted(DOCS.rglob("*.md"))]
    if hand_written_only:
        files = [f for f in files if f != DOCS / "flags.md" and DOCS / "generated" not in f.parents]
    return files


def rel(path: Path) -> str:
    return path.relative_to(ROOT).as_posix()


# Known flags, by introspection: tyro's flags from each training script's `Args`, argparse's from the
# `add_argument` calls of the other scripts.


def tyro_flags(args_class) -> set[str]:
    """`--kebab-name` per field; tyro adds `--no-<name>` for a boolean."""
    hints = typing.get_type_hints(args_class)
    flags = {"--help"}
    for field in dataclasses.fields(args_class):
        name = "--" + field.name.replace("_", "-")
        flags |= {name, "--no-" + name[2:]} if hints[field.name] is bool else {name}
    return flags


def argparse_flags(path: Path) -> set[str]:
    """The long options of every `add_argument` call in a script (`--no-` too for BooleanOptionalAction)."""
    flags = {"--help"}
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "add_argument":
            negated = any(k.arg == "action" and "BooleanOptionalAction" in ast.unparse(k.value) for k in node.keywords)
            for arg in node.args:
                if isinstance(arg, ast.Constant) and isinstance(arg.value, str) and arg.value.startswith("--"):
                    flags |= {arg.value, "--no-" + arg.value[2:]} if negated else {arg.value}
    return flags


@cache
def script_flags() -> dict[str, set[str]]:
    """Repository-relative script path -> its flags."""
    scripts = {f"algos/{name}.py": tyro_flags(load_script(name).Args) for name in ("mappo_lora", "a2po_lora")}
    for path in [*sorted((ROOT / "benchmarks").glob("*.py")), DOCS / "generate.py"]:
        if "add_argument" in path.read_text():
            scripts[rel(path)] = argparse_flags(path)
    return scripts


def find_script(name: str, scripts: dict[str, set[str]]) -> str | None:
    """The known script a path names: `algos/mappo_lora.py`, `./benchmarks/reproduce.py`, `reproduce.py`."""
    name = name.removeprefix("./")
    if name in scripts:
        return name
    matches = [s for s in scripts if s.rsplit("/", 1)[-1] == name]
    return matches[0] if len(matches) == 1 else None


# Where flags appear: command lines (code-block lines, code spans) and prose.


def segments(text: str):
    """`(line, kind, text)` pieces of a markdown text: kind is "command" for a line of a (non-python)
    code block, backslash continuations joined, or an inline code span, and "prose" for the rest.
    Code spans and prose are found per paragraph, since a code span may wrap across lines."""
    text = HTML_COMMENT.sub(lambda m: re.sub(r"[^\n]", " ", m.group(0)), text)
    lines = text.splitlines()
    paragraph: list[tuple[int, str]] = []

    def flush():
        if paragraph:
            start, joined = paragraph[0][0], "\n".join(line for _, line in paragraph)
            position = 0
            for match in CODE_SPAN.finditer(joined):
                yield start + joined.count("\n", 0, position), "prose", joined[position : match.start()]
                yield start + joined.count("\n", 0, match.start()), "command", match[2].replace("\n", " ")
                position = match.end()
            yield start + joined.count("\n", 0, position), "prose", joined[position:]
            paragraph.clear()

    i = 0
    while i < len(lines):
        fence = FENCE.match(lines[i])
        if not fence:
            if lines[i].strip():
                paragraph.append((i + 1, lines[i]))
            else:
                yield from flush()
            i += 1
            continue
        yield from flush()
        marker, lang, i = fence[1], fence[2].lower(), i + 1
        while i < len(lines) and not lines[i].strip().startswith(marker):
            start, line = i + 1, lines[i]
            while line.endswith("\\") and i + 1 < len(lines):
                i += 1
                line = line[:-1] + " " + lines[i]
            if lang not in PYTHON_LANGS:
                yield start, "command", line
            i += 1
        i += 1
    yield from flush()


def flag_uses(text: str, scripts: dict[str, set[str]]):
    """`(line, flag, script)` for every flag a markdown text names; script None: a bare flag, which
    must exist in some script. Flags after a program that is not one of ours are skipped."""
    for line, kind, piece in segments(text):
        if kind == "prose":
            yield from ((line + piece.count("\n", 0, m.start()), m[0], None) for m in FLAG.finditer(piece))
            continue
        command, *comment = re.split(r"(?:^|\s)#", piece, maxsplit=1)  # a shell comment is prose
        yield from ((line, f, None) for f in FLAG.findall("".join(comment)))
        for part in re.split(r"&&|\|\||[;|]", command):
            match = next((m for m in SCRIPT.finditer(part) if find_script(m[1], scripts)), None)
            if match:
                script, tail = find_script(match[1], scripts), part[match.end() :]
                # Flags in a quoted value or after `=` are passed on (`--flags="--rank 8"`): bare ones.
                quoted = [m.span() for m in re.finditer(r"\"[^\"]*\"|'[^']*'", tail)]
                for m in FLAG.finditer(tail):
                    passed_on = tail[m.start() - 1 : m.start()] == "=" or any(a < m.start() < b for a, b in quoted)
                    yield line, m[0], None if passed_on else script
            elif part.lstrip().startswith(("-", "[-")):  # options alone, e.g. `--rank 8`
                yield from ((line, f, None) for f in FLAG.findall(part))


def unknown_flags(text: str, name: str) -> list[str]:
    scripts = script_flags()
    everything = set().union(*scripts.values())
    problems = []
    for line, flag, script in flag_uses(text, scripts):
        if script is not None and flag not in scripts[script]:
            problems.append(f"{name}:{line}: {flag} is not a flag of {script}")
        elif script is None and flag not in everything:
            problems.append(f"{name}:{line}: {flag} is not a flag of any script ({ANY_SCRIPT})")
    return problems


def test_generated_docs_are_fresh():
    generator = load_generator()
    problems = generator.stale()
    assert not problems, "\n".join(problems)
    assert generator.main(["--check"]) == 0


def test_generate_check_names_stale_and_leftover_files(tmp_path, monkeypatch):
    """On a copy of the scripts: written files are fresh; a changed one and a leftover one are named."""
    generator = load_generator()
    (tmp_path / "algos").mkdir()
    for path in (ROOT / "algos").glob("*.py"):
        shutil.copy(path, tmp_path / "algos" / path.name)
    monkeypatch.setattr(generator, "ROOT", tmp_path)
    assert generator.main([]) == 0 and generator.stale() == []
    (tmp_path / "docs" / "flags.md").write_text("# Flag reference\n")
    (tmp_path / "docs" / "generated" / "old.md").write_text("old\n")
    assert generator.stale() == [
        "docs/flags.md is stale: regenerate it with `python docs/generate.py`",
        "docs/generated/old.md is no longer generated: `python docs/generate.py` deletes it",
    ]
    assert generator.main(["--check"]) == 1
    assert generator.main([]) == 0 and generator.stale() == []


def test_flag_checker_finds_unknown_flags():
    """The checker itself: command lines, wrapped code spans, prose and `--no-` forms."""
    text = (
        "Run `python algos/mappo_lora.py --env 3m --rank 8 --no-squash-actions --lora-layrs fc1` or\n"
        "```bash\npython benchmarks/speed_vs_revision.py --rev HEAD --flags=\"--rank 8\" \\\n"
        "  --rankk 2  # then --ratio\n# comment: --bad-in-comment\n"
        "pip install torch --index-url https://x\n```\n"
        "Prose: --pretrained, `--switch-step auto`, and `--help`; `pip install\n--whatever`, --not-a-flag.\n"
        "```python\nrun('--ignored-in-python')\n```\n"
    )
    assert unknown_flags(text, "x.md") == [
        "x.md:1: --lora-layrs is not a flag of algos/mappo_lora.py",
        "x.md:3: --rankk is not a flag of benchmarks/speed_vs_revision.py",
        f"x.md:5: --bad-in-comment is not a flag of any script ({ANY_SCRIPT})",
        f"x.md:9: --not-a-flag is not a flag of any script ({ANY_SCRIPT})",
    ]


def test_docs_name_only_real_flags():
    problems = [p for f in markdown_files(hand_written_only=True) for p in unknown_flags(f.read_text(), rel(f))]
    assert not problems, "flags that no script has:\n" + "\n".join(problems)


def link_targets(text: str):
    """`(line, target)` of every markdown / HTML link and image outside code."""
    for line, kind, piece in segments(text):
        if kind == "prose":
            for pattern in (LINK, REFERENCE, HTML_LINK):
                yield from ((line + piece.count("\n", 0, m.start()), m[1]) for m in pattern.finditer(piece))


def test_relative_links_resolve():
    problems = []
    for file in markdown_files():
        for line, target in link_targets(file.read_text()):
            if re.match(r"^[a-zA-Z][\w+.-]*:|^#|^//", target):
                continue  # a URL, mailto: or an anchor on the page itself
            path = unquote(target.split("#", 1)[0].split("?", 1)[0])
            resolved = ROOT / path.lstrip("/") if path.startswith("/") else file.parent / path
            if not resolved.exists():
                problems.append(f"{rel(file)}:{line}: {target} does not exist")
    assert not problems, "broken relative links:\n" + "\n".join(problems)


LIST_ITEM = re.compile(r"^\s*(?:[-*+]|\d+\.)\s+\S")


def glued_list_items(text: str) -> list[tuple[int, str]]:
    """`(line, text)` of each list that starts on the line after a paragraph's: Python-Markdown
    (mkdocs) needs a blank line there, or it renders the items as that paragraph's text, "- " and all."""
    glued, in_list, previous, after_blank, fenced = [], False, "", True, False
    for number, line in enumerate(text.splitlines(), 1):
        if FENCE.match(line):
            fenced = not fenced
        if fenced or FENCE.match(line):
            previous, after_blank = line, False
            continue
        if not line.strip():
            after_blank = True
            continue
        if LIST_ITEM.match(line):
            if not (in_list or after_blank or previous.lstrip().startswith("#")):
                glued.append((number, line.strip()))
            in_list = True
        elif after_blank and not line.startswith((" ", "\t")):
            in_list = False  # a paragraph after a blank line ends the list
        previous, after_blank = line, False
    return glued


def test_glued_list_items_are_found():
    assert glued_list_items("What this shows:\n- **a** b\n- c\n") == [(2, "- **a** b")]
    assert glued_list_items("Text:\n\n- a\n  more\nlazy line\n- b\n\nNext paragraph.\n1. glued\n") == [(9, "1. glued")]
    assert glued_list_items("# Heading\n- a\n```\ncode\n- not a list\n```\n") == []


def test_lists_start_after_a_blank_line():
    problems = [f"{rel(file)}:{line}: {text[:60]}" for file in markdown_files()
                for line, text in glued_list_items(file.read_text())]
    assert not problems, "a list glued to the paragraph before it (add a blank line):\n" + "\n".join(problems)


# A result quoted in the README must stand on a page its paragraph links to. These numbers in the README's
# prose are not results (a year, a version, a default, the CI level).
README_NOT_RESULTS = {"2025": "the paper's year", "3.10": "the Python version", "95": "the CIs' level",
                      "0.5": "the verdicts' threshold", "30": "the default switch, 30% of the run"}
NUMBER = re.compile(r"(?<![\w.\-/#])(\d+(?:\.\d+)?)(?=[x%kM]?(?![\w.]|\.\d))")  # 1849, 0.36, 0.20x, 12M, 30%


def prose_paragraphs(text: str) -> list[tuple[int, str]]:
    """`(first line, text)` of each paragraph outside code blocks and tables."""
    paragraphs, lines, fenced = [], [], False
    for number, line in enumerate([*text.splitlines(), ""], 1):
        if FENCE.match(line):
            fenced = not fenced
        if fenced or FENCE.match(line) or line.startswith("|") or not line.strip():
            if lines:
                paragraphs.append((lines[0][0], " ".join(text for _, text in lines)))
            lines = []
            continue
        lines.append((number, line))
    return paragraphs


def quoted_numbers(paragraph: str) -> list[str]:
    """The numbers a paragraph states (decimals, and integers from 10), outside code spans and links' targets."""
    prose = CODE_SPAN.sub("", LINK.sub(lambda m: m.group(0).split("](")[0], paragraph))
    return [n for n in NUMBER.findall(prose) if ("." in n or int(n) >= 10) and n not in README_NOT_RESULTS]


def test_quoted_numbers():
    assert quoted_numbers("scores 1849, 0.36 [0.00, 0.76] and 0.20x at 12M (30%, `--seed 7`), 5 seeds") == \
        ["1849", "0.36", "0.00", "0.76", "0.20", "12"]
    assert quoted_numbers("see [the 2026 grid](docs/results.md#grid-2026) v1.2.3") == ["2026"]


def test_readme_numbers_are_on_the_pages_they_link():
    """Every number the README's prose states stands on a page that paragraph links to (the generated
    tables, or the page that gives the command beside its numbers)."""
    problems = []
    for line, paragraph in prose_paragraphs(README.read_text()):
        targets = [t.split("#")[0] for t in LINK.findall(paragraph) if not re.match(r"^[a-zA-Z][\w+.-]*:", t)]
        pages = "\n".join((ROOT / t).read_text() for t in targets if t.endswith(".md") and (ROOT / t).exists())
        missing = [n for n in quoted_numbers(paragraph)
                   if not re.search(rf"(?<![\d.]){re.escape(n)}(?!\d|\.\d)", pages)]
        if missing:
            problems.append(f"README.md:{line}: {', '.join(missing)} on none of the pages it links "
                            f"({', '.join(targets) or 'no links'})")
    assert not problems, "README numbers without their page:\n" + "\n".join(problems)


def test_readme_is_short():
    lines = len(README.read_text().splitlines())
    assert lines <= README_MAX_LINES, f"README.md has {lines} lines, at most {README_MAX_LINES}: move detail to docs/"


def python_blocks(text: str) -> list[tuple[int, str]]:
    """`(first line, code)` of each fenced python block."""
    blocks, lines, i = [], text.splitlines(), 0
    while i < len(lines):
        fence = FENCE.match(lines[i])
        if fence:
            end = next((j for j in range(i + 1, len(lines)) if lines[j].strip().startswith(fence[1])), len(lines))
            if fence[2].lower() in PYTHON_LANGS:
                blocks.append((i + 2, "\n".join(lines[i + 1 : end]) + "\n"))
            i = end
        i += 1
    return blocks


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    """A MAPPO run on 3m small enough for the README's examples: 2000 steps, rank-4 adapters from 1000."""
    runs = tmp_path_factory.mktemp("runs")
    command = [sys.executable, "algos/mappo_lora.py", "--env", "3m", "--total-timesteps", "2000", "--num-envs", "2",
               "--num-steps", "100", "--rank", "4", "--switch-step", "1000", "--eval-episodes", "1",
               "--no-progress-bar", "--runs-dir", str(runs), "--run-name", "tiny"]
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    return runs / "tiny"


def test_readme_python_blocks_run(request):
    blocks = python_blocks(README.read_text())
    assert blocks, "README.md has no ```python block: it should show the library in use (sb3_lorasa.policy.load_policy)"
    run = request.getfixturevalue("tiny_run") if any(PLACEHOLDER_RUN in code for _, code in blocks) else None
    failures = []
    for line, code in blocks:
        done = subprocess.run([sys.executable, "-c", code.replace(PLACEHOLDER_RUN, str(run))], cwd=ROOT,
                              capture_output=True, text=True, timeout=300)
        if done.returncode != 0:
            failures.append(f"README.md:{line}: the python block exits {done.returncode}:\n{done.stderr[-2000:]}")
    assert not failures, "\n\n".join(failures)


def test_no_figure_at_repository_root():
    listed = subprocess.run(["git", "ls-files", "*.png"], cwd=ROOT, capture_output=True, text=True)
    if listed.returncode == 0:
        files = listed.stdout.split()
    else:  # not a git checkout
        files = [p.name for p in ROOT.glob("*.png")]
    at_root = [f for f in files if "/" not in f]
    assert not at_root, f"figures at the repository root (move them under docs/): {', '.join(at_root)}"


def table_rows(text: str, header: str) -> list[str]:
    """The rows of the markdown table whose header line starts with `header`, header included."""
    lines = text.splitlines()
    start = next((i for i, line in enumerate(lines) if line.startswith(header)), None)
    assert start is not None, f"no table starting with {header!r}"
    end = next((i for i in range(start, len(lines)) if not lines[i].startswith("|")), len(lines))
    return lines[start:end]


def test_readme_claims_table_is_the_results_pages():
    """The README shows the claims table that docs/benchmarks/claims.md holds (the results page
    includes that file), so the two cannot drift apart."""
    claims = ROOT / "docs" / "benchmarks" / "claims.md"
    assert table_rows(README.read_text(), "| paper claim") == table_rows(claims.read_text(), "| paper claim"), (
        "README.md's claims table differs from docs/benchmarks/claims.md: update both together")
