"""The options reference of README.md, generated from the Typer app (one table per command).

    python scripts/cli_reference.py            # print every table
    python scripts/cli_reference.py --write    # rewrite README.md's tables in place

tests/test_readme.py fails when README.md and the app disagree, so a new or
changed option cannot go undocumented.
"""
from __future__ import annotations

import re
import sys
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def _command_tables() -> dict[str, str]:
    import typer

    from mcube.cli import app

    root = typer.main.get_command(app)
    out = {}
    for name, cmd in sorted(root.commands.items()):
        rows = ["| option | meaning | default |", "|---|---|---|"]
        for p in cmd.params:
            if getattr(p, "param_type_name", "") != "option":
                continue
            names = ", ".join(f"`{o}`" for o in [*p.opts, *p.secondary_opts])
            meaning, default = split_default(p.help or "", p)
            if getattr(p, "required", False):
                default = "required"
            rows.append(f"| {names} | {_cell(meaning)} | {_cell(default)} |")
        out[name] = "\n".join(rows)
    return out


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def split_default(help_text: str, param) -> tuple[str, str]:
    """(meaning, default) of an option: a "Default ..." sentence of its help, else its Typer default."""
    text = " ".join(help_text.split())
    m = re.search(r"(?:^|(?<=[.;]) )Default:? (?P<d>.*)$", text)
    if m:
        return text[: m.start()].rstrip(" ;"), m.group("d").rstrip(".")
    if getattr(param, "is_flag", False) and not param.secondary_opts:
        return text, "off"
    if param.default is None:
        return text, "none"
    return text, f"`{param.default}`"


def rewrite(text: str) -> str:
    for name, table in _command_tables().items():
        pattern = re.compile(rf"(<!-- options:{name} -->\n)(?:.*?\n)?(<!-- /options:{name} -->)", re.S)
        if not pattern.search(text):
            raise SystemExit(f"README.md has no <!-- options:{name} --> block")
        text = pattern.sub(lambda m: m.group(1) + table + "\n" + m.group(2), text)
    return text


if __name__ == "__main__":
    if "--write" in sys.argv:
        README.write_text(rewrite(README.read_text(encoding="utf-8")), encoding="utf-8")
    else:
        for name, table in _command_tables().items():
            print(f"## {name}\n{table}\n")
