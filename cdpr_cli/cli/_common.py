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
