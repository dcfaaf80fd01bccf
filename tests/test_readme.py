"""README.md says what the command line does: every command and option, with its default (issue #18.7)."""
from __future__ import annotations

import re
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "scripts"))

import cli_reference  # noqa: E402


def test_options_reference_matches_the_app():
    text = cli_reference.README.read_text(encoding="utf-8")
    assert cli_reference.rewrite(text) == text, "README's options reference is stale: python scripts/cli_reference.py --write"


def test_every_command_is_listed_and_every_option_has_help_and_a_default():
    import typer

    from mcube.cli import app

    text = cli_reference.README.read_text(encoding="utf-8")
    listing = text[text.index("## Commands"):text.index("### `mcube extract` examples")]
    for name, cmd in typer.main.get_command(app).commands.items():
        assert f"mcube {name}" in listing, f"`mcube {name}` missing from README's command list"
        for p in cmd.params:
            if getattr(p, "param_type_name", "") != "option":
                continue
            assert p.help, f"mcube {name} {p.opts[0]} has no help"
            meaning, default = cli_reference.split_default(p.help, p)
            assert default, f"mcube {name} {p.opts[0]}: no default said"


def test_the_two_readme_commands_are_there():
    text = cli_reference.README.read_text(encoding="utf-8")
    assert "pip install . && mcube extract sample_data/ct_phantom.nii.gz --iso 300 -o out/" in text
    block = re.search(r"<!-- test-command -->\s*```\s*(.*?)\s*```\s*<!-- /test-command -->", text, re.S)
    assert block and block.group(1).startswith('pip install ".[test]" && python -m pytest')
