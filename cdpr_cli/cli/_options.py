"""Click options made from the declarations of :mod:`cdpr_cli.options`, shown under labelled groups in
``--help`` (click-option-group: plain text on any terminal or pipe, the commands' parsing untouched).

:func:`options` turns declarations into one decorator, the way sqlite-utils stacks its shared option
tuples; :func:`estimate_options` is the one estimate, tune and sweep share.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from typing import Any, TypeVar

import click
from click_option_group import OptionGroup

from cdpr_cli.jobs.estimate import EstimateConfig
from cdpr_cli.options import ESTIMATE, GROUPS, Option, out_of_range, pick

F = TypeVar("F", bound=Callable[..., Any])

#: one group object per heading (click-option-group keeps each command's members apart)
_GROUPS = {key: OptionGroup(title, help=text) for key, (title, text) in GROUPS.items()}


def _int_list(ctx, param, value: str | None):  # noqa: ANN001, ANN202 - click callback
    if value is None:
        return None
    try:
        out = tuple(int(v) for v in value.split(",") if v.strip())
    except ValueError:
        raise click.BadParameter(f"expected motor numbers like 1,2,3, got {value!r}") from None
    if not out:
        raise click.BadParameter("empty motor list")
    return out


def _xyz(ctx, param, value: str | None):  # noqa: ANN001, ANN202 - click callback
    if value is None:
        return None
    try:
        out = tuple(float(v) for v in value.split(","))
    except ValueError:
        out = ()
    if len(out) != 3:
        raise click.BadParameter(f"expected x,y,z in metres, got {value!r}")
    return out


class Bounded(click.ParamType):
    """A float within bounds (:func:`~cdpr_cli.options.out_of_range`): nan, inf and a value outside them are
    refused as the command line is parsed, with one line naming the option and its range, before any file is
    read or anything allocated."""

    name = "float"

    def __init__(self, minimum: float | None = None, maximum: float | None = None, *, above: bool = False) -> None:
        self.minimum, self.maximum, self.above = minimum, maximum, above

    def convert(self, value, param, ctx):  # noqa: ANN001, ANN201 - click's signature
        x = click.FLOAT.convert(value, param, ctx)
        if problem := out_of_range(x, self.minimum, self.maximum, above=self.above):
            self.fail(problem, param, ctx)
        return x


def click_attrs(opt: Option, help: str | None = None) -> dict[str, Any]:
    """The keyword arguments of ``click.option`` for a declared option (its kind's click form)."""
    attrs: dict[str, Any] = {"help": opt.help if help is None else help}
    if opt.kind == "flag":
        attrs["is_flag"] = True
        if opt.default:
            attrs["default"] = opt.default
    elif not opt.required:
        attrs["default"] = opt.default
    if opt.kind == "choice":
        attrs["type"] = click.Choice(opt.choices())
    elif opt.kind == "float":
        attrs["type"] = Bounded(opt.minimum, opt.maximum, above=opt.above)
    elif opt.kind == "int":
        attrs["type"] = click.IntRange(min=opt.minimum, max=opt.maximum)
    elif opt.kind == "file":
        attrs["type"] = click.Path(dir_okay=False)
    elif opt.kind == "dir":
        attrs["type"] = click.Path(file_okay=False)
    elif opt.kind == "path":
        attrs["type"] = click.Path()
    elif opt.kind == "motors":
        attrs["callback"] = _int_list
    elif opt.kind == "xyz":
        attrs["callback"] = _xyz
    for name in ("metavar", "envvar"):
        if getattr(opt, name) is not None:
            attrs[name] = getattr(opt, name)
    if opt.show_default:
        attrs["show_default"] = opt.show_default
    if opt.required:
        attrs["required"] = True
    return attrs


def _decls(opt: Option) -> tuple[str, ...]:
    return (*opt.flags, opt.param) if opt.param != opt.flag.lstrip("-").replace("-", "_") else opt.flags


def options(*opts: Option, help: Mapping[str, str] | None = None, grouped: bool = True) -> Callable[[F], F]:
    """One decorator adding ``opts`` to a command, each group's together in the order of
    :data:`~cdpr_cli.options.GROUPS`, under its heading (``grouped=False``: plain options, no heading).

    ``help`` replaces the declared help of some options (by key) where a command means them its own way.
    """
    order = list(GROUPS)
    ordered = sorted(opts, key=lambda o: order.index(o.group)) if grouped else list(opts)
    texts = dict(help or {})
    if unknown := set(texts) - {o.key for o in opts}:
        raise ValueError(f"help for options not given: {sorted(unknown)}")

    def decorate(f: F) -> F:
        for opt in reversed(ordered):
            add = _GROUPS[opt.group].option if grouped else click.option
            f = add(*_decls(opt), **click_attrs(opt, texts.get(opt.key)))(f)
        return f

    return decorate


def estimate_options(keys: Iterable[str], *extra: Option, help: Mapping[str, str] | None = None) -> Callable[[F], F]:
    """A command's own ``extra`` options and the declared ones of ``keys`` (of
    :data:`~cdpr_cli.options.ESTIMATE` and :data:`~cdpr_cli.options.SHARED`), grouped, the command's own
    first in each group: estimate, tune and sweep each take theirs through this one decorator."""
    return options(*extra, *pick(keys), help=help)


def estimate_config(values: Mapping[str, Any], **fields: Any) -> EstimateConfig:
    """The EstimateConfig of a command's declared option values (by parameter name; a negated flag such as
    ``no_checks`` sets its field to the opposite) and the ``fields`` the command works out itself."""
    declared = {o.param: o for o in ESTIMATE if o.target and not o.target.startswith("read.")}
    if unknown := set(values) - set(declared):
        raise TypeError(f"not estimate options: {sorted(unknown)}")
    kw = {declared[k].target: (not v) if declared[k].negated else v for k, v in values.items()}
    return EstimateConfig(**kw, **fields)
