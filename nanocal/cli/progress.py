"""Progress bars of the command line: a rich bar on stderr behind a ``nanocal.progress`` callback.

    with progress_bar("diagnose") as progress:
        results = commands.diagnose.run(..., progress=progress)

The library and the commands only call ``progress(text, fraction)``; the bar is built here, and it
is transient (gone when the work ends), so it never mixes with what a command prints.
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator

from nanocal.progress import Progress

__all__ = ["progress_bar"]


@contextmanager
def progress_bar(title: str, *, console=None) -> Iterator[Progress]:
    """A transient bar titled ``title`` on stderr (or ``console``); yields ``progress(text, fraction)``.

    The bar shows the title, the latest text, the fraction done (0..1) and the elapsed time.
    """
    from rich.console import Console
    from rich.progress import BarColumn, TaskProgressColumn, TextColumn, TimeElapsedColumn
    from rich.progress import Progress as RichProgress

    console = console if console is not None else Console(stderr=True)
    if not console.is_terminal:  # a pipe or a file: no bar (rich would still leave an empty line)
        yield lambda text, fraction: None
        return
    bar = RichProgress(TextColumn("{task.description}"), BarColumn(), TaskProgressColumn(), TimeElapsedColumn(),
                       transient=True, console=console)
    with bar:
        task = bar.add_task(title, total=1.0)

        def update(text: str, fraction: float) -> None:
            bar.update(task, description=f"{title}: {text}" if text else title,
                       completed=min(max(float(fraction), 0.0), 1.0))

        yield update
