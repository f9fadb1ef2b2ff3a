"""Options and helpers shared by the command modules."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager

import click

robot_option = click.option(
    "--robot", "robot_path", type=click.Path(dir_okay=False), default=None,
    help="Robot description (TOML, schemas/robot.schema.json). Default: the paper's prototype.",
)
quiet_option = click.option("--quiet", "-q", is_flag=True, help="No progress bar and no summary.")


@contextmanager
def progress(total: int, label: str, quiet: bool) -> Iterator[Callable[[int], None]]:
    """A callback ``advance(k)`` driving a click progress bar on stderr (a no-op with --quiet)."""
    if quiet or total <= 0:
        yield lambda k: None
        return
    with click.progressbar(length=total, label=label, file=click.get_text_stream("stderr")) as bar:
        yield bar.update


class ClickProgress:
    """A :class:`cdpr_cli.progress.Progress` drawing click progress bars on stderr; silent when quiet."""

    def __init__(self, quiet: bool) -> None:
        self.quiet = quiet
        self._bar = None

    def start(self, total: int, label: str) -> None:
        self.close()
        stream = click.get_text_stream("stderr")
        if self.quiet or total <= 0 or not stream.isatty():  # no bar in logs and pipes
            return
        self._bar = click.progressbar(length=total, label=label, file=click.get_text_stream("stderr"))
        self._bar.__enter__()

    def advance(self, k: int) -> None:
        if self._bar is not None:
            self._bar.update(k)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.__exit__(None, None, None)
            self._bar = None

    def __enter__(self) -> ClickProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
