"""The command line's options layer: each flag, its default, its help and its check written once.

Two sources of flags:

- **Configs.** :func:`add_config_options` turns fields of a frozen config dataclass into flags:
  the flag's default is the field's value in a given instance (a recipe), its help the field's
  entry in the class docstring's ``Attributes:`` section, and its check the class's own
  ``__post_init__``, run on each value as it is parsed (so ``--lr -1`` fails at once, naming
  ``--lr``). :func:`config_from_args` builds the instance back from the parsed flags.
- **Shared flags.** :data:`OPTIONS` holds the flags several commands take (``--seed``,
  ``--workers``, ``--no-progress``, ``--rect``, ...); :func:`add_options` adds them by name,
  with a command's own default where it differs.

:class:`HelpFormatter` makes every command's ``--help`` show each option's default. Parse-time
checks raise :class:`argparse.ArgumentTypeError`, so argparse reports ``argument --lr: ...``
and exits with status 2. Standard library only.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import re
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from .checks import check_int, check_number

__all__ = [
    "OPTIONS",
    "HelpFormatter",
    "Option",
    "add_config_options",
    "add_options",
    "attribute_help",
    "config_from_args",
    "integer",
    "number",
]


class HelpFormatter(argparse.HelpFormatter):
    """Appends ``(default: X)`` to each option's help unless the help already says it or there
    is nothing to show (no default, a switch that is off, or a suppressed default)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if (
            "%(default)" in text
            or "default:" in text
            or default is None
            or default is False
            or default is argparse.SUPPRESS
            or not action.option_strings
        ):
            return text
        shown = " ".join(map(str, default)) if isinstance(default, (tuple, list)) else default
        return f"{text} (default: {str(shown).replace('%', '%%')})".strip()


def _typed(
    convert: Callable[[str], Any], noun: str, check: Callable[[Any], Any], name: str
) -> Callable[[str], Any]:
    """An argparse ``type``: ``convert`` the text, then ``check`` the value; both failures are
    ``ArgumentTypeError`` (argparse names the flag)."""

    def parse(text: str) -> Any:
        try:
            value = convert(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {noun}, got {text!r}") from None
        try:
            return check(value)
        except ValueError as e:
            raise argparse.ArgumentTypeError(str(e).removeprefix("value ")) from None

    parse.__name__ = name
    return parse


def integer(low: int | None = None, high: int | None = None) -> Callable[[str], int]:
    """An argparse ``type``: an int in ``[low, high]`` (``None``: unbounded)."""
    return _typed(int, "an int", lambda v: check_int("value", v, low, high), "int")


def number(
    low: float | None = None, high: float | None = None, *, strict: bool = False
) -> Callable[[str], float]:
    """An argparse ``type``: a finite float in ``[low, high]`` (``(low, high]`` if ``strict``)."""

    def check(v: float) -> float:
        return check_number("value", v, low, high, strict=strict, finite=True)

    return _typed(float, "a number", check, "float")


@dataclasses.dataclass(frozen=True)
class Option:
    """One shared flag: its name and :meth:`argparse.ArgumentParser.add_argument` keywords."""

    flag: str
    kwargs: Mapping[str, Any]

    def add(self, parser: argparse.ArgumentParser, **overrides: Any) -> argparse.Action:
        return parser.add_argument(self.flag, **{**self.kwargs, **overrides})


def _option(flag: str, **kwargs: Any) -> Option:
    return Option(flag, kwargs)


#: The robot tasks, Lift first (``stablenode_policy.envs.tasks`` has the others).
TASK_NAMES = ("lift", "can", "square")

#: The flags several commands share. ``add_options(parser, "seed", out=Path(...))`` adds them.
OPTIONS: dict[str, Option] = {
    o.flag.removeprefix("--").replace("-", "_"): o
    for o in (
        _option("--seed", type=integer(0), default=0, help="random seed"),
        _option("--out", type=Path, help="output folder"),
        _option("--no-progress", action="store_true", help="no progress bars"),
        _option("--workers", type=integer(1), default=2, help="worker processes"),
        _option("--threads", type=integer(1), help="torch CPU threads (default: torch's)"),
        _option("--force", action="store_true", help="start over, replacing what OUT holds"),
        _option("--trials", type=integer(1), default=1000, help="trials to run"),
        _option("--checkpoint", type=Path, help="a checkpoint (model.pt of stablenode train)"),
        _option(
            "--task",
            choices=TASK_NAMES,
            default="lift",
            help="lift, or robomimic's can (PickPlaceCan) or square (NutAssemblySquare)",
        ),
        _option(
            "--rect",
            type=number(0, strict=True),
            nargs=2,
            metavar=("HALF_X", "HALF_Y"),
            help="half-widths (m) of the rectangle the cube is placed in, centred on the table",
        ),
        _option(
            "--backend",
            choices=("local", "ray"),
            default="local",
            help="where the jobs run: local, on this machine (evaluate: --workers processes; "
            "lasa: one pair after another), or as Ray tasks (pip install "
            "'stablenode-policy[ray]')",
        ),
        _option(
            "--address",
            help="with --backend ray: the cluster to join (auto, HOST:PORT); default: start a "
            "local instance with --workers CPUs",
        ),
    )
}


def add_options(parser: argparse.ArgumentParser, *names: str, **defaults: Any) -> None:
    """Add the shared flags ``names`` (keys of :data:`OPTIONS`); ``defaults`` (by name) replace
    their defaults, e.g. ``add_options(p, "out", out=Path("runs/x"))``."""
    unknown = set(defaults) - set(names)
    if unknown:
        raise ValueError(f"defaults for flags not added: {sorted(unknown)}")
    for name in names:
        if name not in OPTIONS:
            raise KeyError(f"no shared option {name!r}; known: {', '.join(OPTIONS)}")
        extra = {"default": defaults[name]} if name in defaults else {}
        OPTIONS[name].add(parser, **extra)


_ROLES = re.compile(r":(?:math|class|func|meth|data|attr|mod):`~?([^`]*)`")


def _plain(text: str) -> str:
    text = _ROLES.sub(lambda m: m.group(1).rsplit(".", 1)[-1], text)
    text = re.sub(r"\\+([A-Za-z]+)", r"\1", text.replace("``", ""))  # \\alpha -> alpha
    return re.sub(r"\s+", " ", text).strip()


def attribute_help(cls: type) -> dict[str, str]:
    """Each field's entry in ``cls``'s docstring ``Attributes:`` section, as plain text (its
    first sentence; Sphinx roles and literals unwrapped). ``a, b: text`` gives both names."""
    doc = inspect.getdoc(cls) or ""
    lines = doc.splitlines()
    try:
        start = next(i for i, line in enumerate(lines) if line.strip() == "Attributes:")
    except StopIteration:
        return {}
    entries: dict[str, list[str]] = {}
    current: list[str] | None = None
    indent = None
    for line in lines[start + 1 :]:
        if not line.strip():
            continue
        depth = len(line) - len(line.lstrip())
        if depth == 0:
            break
        indent = depth if indent is None else indent
        head = re.match(r"\s*([\w, ]+):\s*(.*)", line)
        if depth == indent and head:
            current = [head.group(2)]
            for name in head.group(1).split(","):
                entries[name.strip()] = current
        elif current is not None:
            current.append(line.strip())
    out = {}
    for name, parts in entries.items():
        text = _plain(" ".join(parts))
        # the first sentence: up to a full stop before a capital, or a semicolon
        out[name] = re.match(r"(.*?)(?:\.(?=\s+[A-Z])|;(?=\s)|\.?$)", text).group(1)
    return out


def _field_type(tp: Any) -> tuple[Any, bool]:
    """``(type, optional)`` of a field annotation, ``X | None`` unwrapped."""
    if isinstance(tp, types.UnionType) or typing.get_origin(tp) is typing.Union:
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0], True
    return tp, False


def _flag(name: str, flags: Mapping[str, str]) -> str:
    return flags.get(name, "--" + name.replace("_", "-"))


def add_config_options(
    parser: argparse.ArgumentParser,
    config: Any,
    fields: Sequence[str],
    *,
    flags: Mapping[str, str] | None = None,
    help: Mapping[str, str] | None = None,
    choices: Mapping[str, Sequence[str]] | None = None,
    unset: Sequence[str] = (),
) -> None:
    """One flag per field of the frozen dataclass instance ``config``.

    Arguments:
        config: the defaults (e.g. a command's recipe); its class gives types, help and checks.
        fields: the fields to expose, in ``--help`` order.
        flags: flag names that are not ``--field-name``.
        help: help texts that replace the docstring's.
        choices: allowed values of ``str`` fields.
        unset: fields whose flag defaults to ``None`` (the command fills them in; say how in
            ``help``).

    ``int``, ``float`` and ``str`` fields take one value, ``tuple`` fields one or more (a
    ``tuple[float, float]`` exactly two), ``bool`` fields ``--x`` / ``--no-x``. Each value is
    checked as parsed by building ``config`` with it (``dataclasses.replace``).
    """
    cls = type(config)
    hints = typing.get_type_hints(cls)
    docs = attribute_help(cls) | dict(help or {})
    flags, choices = dict(flags or {}), dict(choices or {})
    known = {f.name for f in dataclasses.fields(cls)}
    for name in fields:
        if name not in known:
            raise ValueError(f"{cls.__name__} has no field {name!r}")
        tp, _ = _field_type(hints[name])
        default = None if name in unset else getattr(config, name)
        kwargs: dict[str, Any] = {"default": default, "help": docs.get(name, ""), "dest": name}
        if tp is bool:
            kwargs["action"] = argparse.BooleanOptionalAction
        else:
            element, nargs = tp, None
            if typing.get_origin(tp) is tuple:
                args = typing.get_args(tp)
                element = args[0]
                nargs = "+" if len(args) == 2 and args[1] is Ellipsis else len(args)
            kwargs["type"] = _checked(config, name, element, nargs is None)
            if nargs is not None:
                kwargs["nargs"], kwargs["metavar"] = nargs, element.__name__.upper()
            if name in choices:
                kwargs["choices"] = tuple(choices[name])
        parser.add_argument(_flag(name, flags), **kwargs)


def _checked(config: Any, name: str, element: type, whole: bool) -> Callable[[str], Any]:
    """Parse one value of field ``name``; for a scalar field, check it by building ``config``
    with it."""

    def parse(text: str) -> Any:
        try:
            value = element(text)
        except ValueError:
            noun = {int: "an int", float: "a number"}.get(element, element.__name__)
            raise argparse.ArgumentTypeError(f"expected {noun}, got {text!r}") from None
        if whole:
            try:
                dataclasses.replace(config, **{name: value})
            except (ValueError, TypeError) as e:
                raise argparse.ArgumentTypeError(str(e)) from None
        return value

    parse.__name__ = element.__name__
    return parse


def config_from_args(
    args: argparse.Namespace,
    config: Any,
    fields: Sequence[str],
    *,
    flags: Mapping[str, str] | None = None,
) -> Any:
    """``config`` with ``fields`` replaced by the parsed flags (those left ``None`` keep
    ``config``'s value). A value the config refuses raises ``ValueError`` naming its flag."""
    values = {}
    for name in fields:
        value = getattr(args, name)
        if value is None:
            continue
        values[name] = tuple(value) if isinstance(value, list) else value
    for name, value in values.items():
        try:
            dataclasses.replace(config, **{name: value})
        except (ValueError, TypeError) as e:
            raise ValueError(f"{_flag(name, flags or {})}: {e}") from None
    return dataclasses.replace(config, **values)
