"""Write the docs site's generated pages, or check that they are up to date.

    python docs/generate.py          # write docs/flags.md and docs/generated/*.md
    python docs/generate.py --check  # write nothing; exit 1 naming each stale file

docs/flags.md is the flag reference of both training scripts. Each script file is imported as a
module; a flag's type and default come from its `Args` dataclass, its help from the string literal
right under the field (read from the source with `ast`, where tyro reads it too), its section from
the `# ---- Title ----` comment above the first field of each, and the per-env default tables from
the module's dicts. docs/generated/<algo>_details.md turn each script's module docstring into
markdown, for the algorithm pages to include with `--8<-- "docs/generated/mappo_details.md"`.
The output holds no dates and no absolute paths, so `--check` gives the same answer on every machine.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import importlib.util
import inspect
import re
import sys
import textwrap
import types
import typing
from pathlib import Path

import tyro

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = {"mappo": "algos/mappo_lora.py", "a2po": "algos/a2po_lora.py"}
FAMILIES = {"MAMUJOCO_DEFAULTS": "MaMuJoCo", "COMBAT_DEFAULTS": "combat maps"}
GENERATED_DIR = "docs/generated"
COMMAND = "python docs/generate.py"
ITEM = re.compile(r"^\s*(\[\d+\]|-)\s+(.*)$")  # a docstring list item: " [3] text" or " - text"
SUPPRESS = typing.get_args(tyro.conf.Suppress[int])[1]  # the marker of an `Args` field that is not a flag
SECTION = re.compile(r"#\s*-{2,}\s*(.*?)\s*-*")  # a comment "# ---- PPO [8] ----" in `Args`: a section of flags


def load_script(rel: str) -> types.ModuleType:
    """The script file as a module (under its file name, as tests/_scripts.py loads it)."""
    name = Path(rel).stem
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, ROOT / rel)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


def args_class(rel: str) -> ast.ClassDef:
    return next(n for n in ast.parse((ROOT / rel).read_text()).body if isinstance(n, ast.ClassDef) and n.name == "Args")


def field_help(rel: str) -> dict[str, str]:
    """Each `Args` field's help: the string literal right under it, its lines joined."""
    cls = args_class(rel)
    helps = {}
    for node, after in zip(cls.body, cls.body[1:], strict=False):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and isinstance(after, ast.Expr)
                and isinstance(after.value, ast.Constant) and isinstance(after.value.value, str)):
            helps[node.target.id] = " ".join(inspect.cleandoc(after.value.value).split())
    return helps


def field_sections(rel: str) -> dict[str, str]:
    """The `Args` fields that open a section (a `# ---- Title ----` comment on the line above) -> title."""
    source = (ROOT / rel).read_text().splitlines()
    sections = {}
    for node in args_class(rel).body:
        if isinstance(node, ast.AnnAssign) and (match := SECTION.fullmatch(source[node.lineno - 2].strip())):
            sections[node.target.id] = match[1]
    return sections


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def md(text: str, table: bool = False) -> str:
    """Markdown for plain text: code spans stay as they are; elsewhere `*`, `<`, word-edge `_`
    (and `|` in a table) are escaped, so the text renders as written."""
    parts = re.split(r"(`[^`]*`)", text)
    for i in range(0, len(parts), 2):
        part = parts[i].replace("\\", "\\\\").replace("*", r"\*").replace("<", "&lt;")
        part = re.sub(r"(?<!\w)_|_(?!\w)", r"\_", part)
        parts[i] = part.replace("|", r"\|") if table else part
    return "".join(parts)


def code(value) -> str:
    """A value as a code span, written as it would be given on the command line."""
    if isinstance(value, tuple):
        value = " ".join(map(str, value))
    return f"`{value}`"


def type_text(tp) -> str:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is typing.Literal:
        return "{" + ", ".join(map(str, args)) + "}"
    if origin in (typing.Union, types.UnionType):
        return " or ".join(type_text(a) for a in args)
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
        return type_text(args[0]) + " ..."
    return "None" if tp is type(None) else getattr(tp, "__name__", str(tp))


def num(value: float) -> str:
    """1.2e7, 3e6, 200000: `:g` without its exponent's sign and zeros."""
    return re.sub(r"e\+?0*(\d)", r"e\1", f"{value:g}")


def row(*cells: str) -> str:
    return "| " + " | ".join(cells) + " |"


def suppressed(module: types.ModuleType) -> set[str]:
    """The `Args` fields that are not flags (`tyro.conf.Suppress`)."""
    hints = typing.get_type_hints(module.Args, include_extras=True)
    return {name for name, tp in hints.items() if SUPPRESS in typing.get_args(tp)[1:]}


def flag_table(module: types.ModuleType, rel: str, per_env: set[str]) -> list[str]:
    helps, sections, hints = field_help(rel), field_sections(rel), typing.get_type_hints(module.Args)
    lines = [row("flag", "type", "default", "help"), row("---", "---", "---", "---")]
    for field in dataclasses.fields(module.Args):
        name, tp = field.name, hints[field.name]
        if name in suppressed(module):
            continue
        if name in sections:
            lines.append(row(f"**{md(sections[name], table=True)}**", "", "", ""))
        names = f"`{flag(name)}`" + (f" / `--no-{flag(name)[2:]}`" if tp is bool else "")
        default = field.default if field.default is not dataclasses.MISSING else field.default_factory()
        shown = code(default) + (" (per env)" if default is None and name in per_env else "")
        lines.append(row(names, f"`{type_text(tp)}`", shown, md(helps.get(name, ""), table=True)))
    return lines


def env_tables(module: types.ModuleType) -> list[str]:
    """The per-env-family defaults, the per-env overrides and the paper's switch points."""
    families = {label: getattr(module, name) for name, label in FAMILIES.items() if hasattr(module, name)}
    keys = list(dict.fromkeys(k for table in families.values() for k in table))
    lines = ["Defaults by env family (" + ", ".join(f"`{n}`" for n in FAMILIES if hasattr(module, n)) + "):", ""]
    lines += [row("flag", *families), row(*["---"] * (len(families) + 1))]
    lines += [row(f"`{flag(k)}`", *(code(t[k]) if k in t else "flag default" for t in families.values()))
              for k in keys]
    overrides = getattr(module, "ENV_DEFAULTS", {})
    if overrides:
        lines += ["", "Per-env overrides on top of those (`ENV_DEFAULTS`):", "", row("env", "flags"), row("---", "---")]
        lines += [row(f"`{env}`", ", ".join(f"`{flag(k)} {v}`" for k, v in d.items())) for env, d in overrides.items()]
    switch, budget = getattr(module, "PAPER_SWITCH", {}), getattr(module, "PAPER_BUDGET", None)
    if switch and budget:
        lowest = getattr(module, "MIN_SWITCH_FRACTION", 0.0)
        lines += ["", f"The paper's switch points (`PAPER_SWITCH`) out of its {num(budget)}-step budget: the default "
                  f"`--switch-step` is max(fraction, {lowest:.0%}) x `--total-timesteps` (other envs: {lowest:.0%}).",
                  "", row("env", "paper's switch step", "fraction"), row("---", "---:", "---:")]
        lines += [row(f"`{env}`", num(step), f"{step / budget:.1%}") for env, step in switch.items()]
    return lines


def preset_tables(algo: str) -> list[str]:
    """What `--preset paper` sets with this script: the flags alike everywhere in one line, then a row per
    env for `--sharing ps` (and for the other sharings where their phase 1 differs), and the sources."""
    from sb3_lorasa import presets

    def shown(value) -> str:
        return code(num(value) if isinstance(value, float) else value)

    columns = {(env, sharing): presets.paper_flags(algo, env, sharing)
               for env in presets.MAMUJOCO + presets.SMAC for sharing in ("ps", "nps")}
    names = list(dict.fromkeys(name for flags in columns.values() for name in flags))
    alike = [n for n in names if len({flags[n][0] for flags in columns.values() if n in flags}) == 1
             and all(n in flags for flags in columns.values())]
    varying = [n for n in names if n not in alike]
    rows = []
    for (env, sharing), flags in columns.items():
        phase1 = {n: flags[n][0] for n in varying if n in columns[env, "nps"]}
        if sharing == "ps" or phase1 != {n: columns[env, "ps"][n][0] for n in phase1}:
            label = "ps" if sharing == "ps" else "nps, mtl, seps"
            rows.append(row(f"`{md(env, table=True)}`", label,
                            *(shown(flags[n][0]) if n in flags else "" for n in varying)))
    sources: dict[str, list[str]] = {}
    for flags in columns.values():
        for name, (_, source) in flags.items():
            if f"`{flag(name)}`" not in sources.setdefault(source, []):
                sources[source].append(f"`{flag(name)}`")
    return [
        "`--preset paper` with this script (sb3_lorasa/presets.py) sets, on every env: "
        + ", ".join(f"`{flag(n)} {columns['walker3x2', 'ps'][n][0]}`" for n in alike) + ". Per env, for "
        "`--sharing ps` (PS+LoRA; PS with `--rank 0`), and for the other sharings where their phase 1 differs "
        "(they get no `--rank` or phase-2 values; SePS+LoRA gets its own column of the rank table); a blank "
        "leaves the flag to the script. Given flags win.", "",
        row("env", "sharing", *(f"`{flag(n)}`" for n in varying)), row("---", "---", *["---:"] * len(varying)),
        *rows, "", "Where each value comes from (the paper's table labels, or the authors' file where the tables "
        "are silent):", "", *(f"- {md(source)}: {', '.join(items)}" for source, items in sources.items()),
    ]


def flags_page(modules: dict[str, types.ModuleType]) -> str:
    lines = [
        "# Flag reference",
        "",
        f"*Generated by `{COMMAND}` from the scripts' `Args` dataclasses and default tables: do not edit this "
        "page by hand; change the help text in the script and regenerate.*",
        "",
        "Both scripts read their flags with tyro: `python algos/mappo_lora.py --help` prints the same list. "
        "Flags are the `Args` fields in kebab case. A boolean flag comes as a pair, `--flag` / `--no-flag`. "
        "`--lora-layers` takes one or more layer names separated by spaces. A default of `None` marked "
        "*(per env)* is filled per env family from the tables under each script's flags; other `None` "
        "defaults are explained in their help.",
        "",
    ]
    layers: dict[tuple, list[str]] = {}
    for algo, rel in SCRIPTS.items():
        module = modules[algo]
        per_env = {k for name in FAMILIES for k in getattr(module, name, {})}
        per_env |= {k for overrides in getattr(module, "ENV_DEFAULTS", {}).values() for k in overrides}
        lines += [f"## `{rel}`", "", *flag_table(module, rel, per_env), "", *env_tables(module), ""]
        lines += [f"### `--preset paper` in `{rel}`", "", *preset_tables(algo), ""]
        layers.setdefault(tuple(module.ACTOR_LAYERS), []).append(f"`{rel}`")
    lines += ["## Adapter layers", ""]
    for names, users in layers.items():
        lines += [f"The actor layers that `--lora-layers` chooses from ({' and '.join(users)}; all of them by "
                  f"default): " + ", ".join(f"`{n}`" for n in names) + ".", ""]
    return "\n".join(lines).rstrip("\n") + "\n"


def details_page(module: types.ModuleType, rel: str) -> str:
    """The module docstring as markdown: indented command lines as a code block, `[n]` items as a
    numbered list, `-` items as bullets, everything else as paragraphs; the words as written."""
    lines = [f"<!-- Generated by `{COMMAND}` from the docstring of {rel}: do not edit by hand. -->", ""]
    for block in re.split(r"\n[ \t]*\n", module.__doc__.strip("\n")):
        if all(line.startswith("    ") for line in block.splitlines()):
            lines += ["```bash", *textwrap.dedent(block).splitlines(), "```", ""]
            continue
        head, items = [], []
        for line in block.splitlines():
            match = ITEM.match(line)
            if match:
                items.append([match[1], match[2].strip()])
            elif items:
                items[-1][1] += " " + line.strip()
            else:
                head.append(line.strip())
        if head:
            lines += [md(" ".join(head)), ""]
        for marker, text in items:
            lines.append(f"{marker[1:-1]}. **{marker}** {md(text)}" if marker != "-" else f"- {md(text)}")
        if items:
            lines.append("")
    return "\n".join(lines).rstrip("\n") + "\n"


def render() -> dict[str, str]:
    """Every generated file: repository-relative path -> text."""
    modules = {algo: load_script(rel) for algo, rel in SCRIPTS.items()}
    files = {"docs/flags.md": flags_page(modules)}
    for algo, rel in SCRIPTS.items():
        files[f"{GENERATED_DIR}/{algo}_details.md"] = details_page(modules[algo], rel)
    return files


def leftovers(files: dict[str, str]) -> list[str]:
    """Files in docs/generated/ that the generator no longer writes."""
    return sorted(p.relative_to(ROOT).as_posix() for p in (ROOT / GENERATED_DIR).glob("*.md")
                  if p.relative_to(ROOT).as_posix() not in files)


def stale() -> list[str]:
    """One line per generated file that is missing, out of date or no longer generated."""
    files = render()
    out = [f"{rel} is stale: regenerate it with `{COMMAND}`" for rel, text in files.items()
           if not (ROOT / rel).is_file() or (ROOT / rel).read_text() != text]
    return out + [f"{rel} is no longer generated: `{COMMAND}` deletes it" for rel in leftovers(files)]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--check", action="store_true", help="write nothing; exit 1 if a generated file is stale")
    if parser.parse_args(argv).check:
        problems = stale()
        print("\n".join(problems) or "generated docs are up to date", file=sys.stderr if problems else sys.stdout)
        return 1 if problems else 0
    files = render()
    for rel, text in files.items():
        path = ROOT / rel
        if not path.is_file() or path.read_text() != text:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text, newline="\n")
            print(f"wrote {rel}")
    for rel in leftovers(files):
        (ROOT / rel).unlink()
        print(f"deleted {rel}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
