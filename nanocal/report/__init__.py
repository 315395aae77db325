"""Report folders (run.json, report.html, figures) written by the command layer."""

__all__ = []
