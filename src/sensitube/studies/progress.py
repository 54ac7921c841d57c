"""Progress bars (rich) that stay silent with ``--quiet`` or when not on a terminal."""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Callable, Iterator

__all__ = ["progress"]


@contextlib.contextmanager
def progress(description: str, total: int, quiet: bool = False, *,
             at_most: bool = False) -> Iterator[Callable[[int], None]]:
    """Yield ``advance(n)``; draws a bar on stderr unless ``quiet``.

    ``at_most=True`` reads ``total`` as an upper bound (IPOPT's ``max_iter``): the bar
    shows ``of at most total`` while it runs, and when the block ends its total becomes
    the count reached, so it ends at e.g. ``23/23`` rather than ``200/200``. A count
    beyond ``total`` (several solves in one block) raises the bar's total with it.
    Off a terminal, one line with the final count replaces the bar.
    """
    if quiet:
        yield lambda n=1: None
        return
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    console = Console(file=sys.stderr)
    shown = f"{description} (of at most {total})" if at_most else description
    done = [0]
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), console=console, transient=False,
                  disable=not console.is_terminal and not console.is_jupyter) as bar:
        task = bar.add_task(shown, total=total)

        def advance(n: int = 1) -> None:
            done[0] += n
            bar.update(task, completed=done[0], total=max(total, done[0]))

        yield advance
        final = done[0] if at_most else max(total, done[0])
        if at_most:
            bar.update(task, description=description, completed=done[0], total=final)
        if not console.is_terminal:
            console.print(f"{description}: {done[0]}/{final} done")
