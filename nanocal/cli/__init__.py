"""The CLI layer: Typer options, rich rendering and progress bars on top of the commands."""

from nanocal.cli.app import app
from nanocal.cli.main import main

__all__ = ["app", "main"]
