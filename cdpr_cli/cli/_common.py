"""Options and helpers shared by the command modules."""

from __future__ import annotations

import functools
import os
import shlex
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import click

from cdpr_cli.cli._options import options
from cdpr_cli.errors import ConfigError
from cdpr_cli.ingest.options import ReadOptions, parse_columns
from cdpr_cli.limits import parse_size
from cdpr_cli.options import OPTIONS, READ

robot_option = options(OPTIONS["robot"], grouped=False)
quiet_option = options(OPTIONS["quiet"], grouped=False)
scheduler_option = options(OPTIONS["scheduler"], grouped=False)


JOBS_PER_CPU = 4  # worker processes of this machine at most per CPU: more only share the cores and add memory


def invocation(ctx: click.Context) -> str:
    """The command as a user would type it again, from what click parsed (``sys.argv`` is another program's when
    the command runs inside one, e.g. a test runner): the command path, then every option not at its default,
    then the arguments."""
    words: list[str] = ["cdpr", ctx.info_name or ""]
    args: list[str] = []
    for p in ctx.command.params:
        value = ctx.params.get(p.name)
        if isinstance(p, click.Argument):
            args += [str(v) for v in (value if isinstance(value, tuple | list) else [value]) if v is not None]
        elif isinstance(p, click.Option) and p.is_flag and not p.secondary_opts and not value:
            continue  # a flag not given (click may hold its default as None, its value as False)
        elif value is not None and value != p.default and p.opts:
            flag = max(p.opts, key=len)
            words += [flag] if p.is_flag else [flag, str(value)]
    return shlex.join([w for w in words + args if w])


def default_jobs(jobs: int | None, scheduler: str | None) -> int:
    """``--jobs`` not given: 1 worker process here, one LocalCluster worker per CPU with ``--scheduler local``.
    Workers of this machine are bounded before any is started (:data:`JOBS_PER_CPU` per CPU): ``-j 100000``
    would start as many processes."""
    if jobs is None:
        return 0 if scheduler == "local" else 1
    cpus = os.cpu_count() or 1
    if scheduler in (None, "local") and jobs > JOBS_PER_CPU * cpus:
        raise ConfigError(f"{jobs} worker processes on this machine's {cpus} CPUs, more than the "
                          f"{JOBS_PER_CPU * cpus} cdpr starts", where="--jobs",
                          hint="0 starts one per CPU; a Dask cluster (--scheduler tcp://...) runs more")
    return jobs


@contextmanager
def progress(total: int, label: str, quiet: bool) -> Iterator[Callable[[int], None]]:
    """A callback ``advance(k)`` driving a click progress bar on stderr (a no-op with --quiet)."""
    if quiet or total <= 0:
        yield lambda k: None
        return
    with click.progressbar(length=total, label=label, file=sys.stderr) as bar:
        yield bar.update


class ClickProgress:
    """A :class:`cdpr_cli.progress.Progress` drawing click progress bars on stderr; silent when quiet."""

    def __init__(self, quiet: bool) -> None:
        self.quiet = quiet
        self._bar = None

    def start(self, total: int, label: str) -> None:
        self.close()
        stream = sys.stderr
        if self.quiet or total <= 0 or not stream.isatty():  # no bar in logs and pipes
            return
        self._bar = click.progressbar(length=total, label=label, file=sys.stderr)
        self._bar.__enter__()

    def advance(self, k: int) -> None:
        if self._bar is not None:
            self._bar.update(k)

    def note(self, text: str) -> None:
        if not self.quiet:
            click.echo(f"cdpr: {text}", err=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.__exit__(None, None, None)
            self._bar = None

    def __enter__(self) -> ClickProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _split(text: str | None) -> tuple[str, ...] | None:
    if text is None:
        return None
    return tuple(p.strip() for p in text.split(",") if p.strip())


def _counts(text: str | None) -> tuple[float, ...] | None:
    if text is None:
        return None
    try:
        return tuple(float(v) for v in _split(text) or ())
    except ValueError:
        raise ConfigError(f"expected counts per revolution like 4096 or 600,600,600,600, got {text!r}",
                          where="--counts-per-rev") from None


def _size(text: str | None) -> int | None:
    if text is None:
        return None
    size = parse_size(text)
    if size is None:
        raise ConfigError(f"expected a size like 2G, 512M or 1500000000, got {text!r}", where="--max-memory")
    return size


def parse_read_options(command: Callable) -> Callable:
    """The log-reading options' values (:data:`~cdpr_cli.options.READ`) handed to ``command`` as one
    ``read_options`` (a :class:`~cdpr_cli.ingest.options.ReadOptions`), besides ``strict`` and ``gap_factor``.

    The values are only parsed here; their validation is :class:`~cdpr_cli.ingest.options.ReadOptions`'
    (a ConfigError, one line, like every other error) and whether an option applies to the log's format is
    :func:`~cdpr_cli.ingest.read_log`'s.
    """

    @functools.wraps(command)
    def wrapper(*args, topic, joints, effort, columns, angle_unit, counts_per_rev, time_unit, max_memory,  # noqa: ANN001, ANN202
                **kwargs):
        kwargs["read_options"] = ReadOptions(
            topic=topic, joints=_split(joints), effort=effort,
            columns=None if columns is None else parse_columns(columns), angle_unit=angle_unit,
            counts_per_rev=_counts(counts_per_rev), time_unit=time_unit, max_memory=_size(max_memory),
        )
        return command(*args, **kwargs)

    return wrapper


def read_options(command: Callable) -> Callable:
    """Add the log-reading options to a command; it receives ``read_options``, ``strict``, ``gap_factor``.

    One decorator for every command that reads a log (fk-band, inspect; estimate and tune take the same
    options through :func:`~cdpr_cli.cli._options.estimate_options`), so a lab's ROS 2 bag or PLC CSV is
    read the same way everywhere.
    """
    return options(*READ)(parse_read_options(command))
