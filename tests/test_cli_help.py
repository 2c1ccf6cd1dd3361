"""`--help`: the top level lists commands in pipeline order; every command shows an example and no
"[default: None]"."""
import re

import click
import typer
from typer.testing import CliRunner

from cli import app

runner = CliRunner()
PIPELINE = ["capture", "recon", "recon-check", "gt", "eval", "run", "batch", "demo", "model"]


def _leaves(group: click.Group, path=()):
    for name, cmd in group.commands.items():
        if isinstance(cmd, click.Group):
            yield from _leaves(cmd, (*path, name))
        else:
            yield (*path, name)


def test_top_level_help_lists_commands_in_pipeline_order():
    r = runner.invoke(app, ["--help"])
    assert r.exit_code == 0, r.output
    listed = re.findall(r"^│ ([a-z][a-z-]*) {2,}", r.output, flags=re.M)
    assert listed == PIPELINE


def test_every_command_has_an_example_and_no_none_default():
    leaves = list(_leaves(typer.main.get_command(app)))
    assert len(leaves) > 15
    for path in leaves:
        r = runner.invoke(app, [*path, "--help"])
        assert r.exit_code == 0, (path, r.output)
        assert "default: None" not in r.output, path
        assert "Example: python cli.py " + " ".join(path) in " ".join(r.output.split()), path
