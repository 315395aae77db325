"""The CLI layer: Typer options, rich rendering and progress bars on top of the commands."""

from nanocal.cli.app import app, main

__all__ = ["app", "main"]
