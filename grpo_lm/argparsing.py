"""One set of option names for YAML files and command-line flags, built from a config dataclass.

A config is a dataclass whose every field has a docstring written under it, CleanRL-style. That
docstring is the field's ``--help`` text, listed under the section comment (``# --- Title ---``)
above the field in its class body. Values are resolved in this order, later wins:

    dataclass defaults  <  the class's ``presets``  <  ``--config FILE.yaml``  <  ``--key value`` flags

where ``presets(values)``, if the class has it, returns values for the options not in ``values`` (the ones YAML and flags
gave) that depend on them: the built-in task's preset, none with ``dataset_name`` (:mod:`grpo_lm.config`). The dataclass
defaults are TRL's.

Every problem (bad YAML, an unknown key, a value of the wrong type or a NaN/inf number) raises :class:`ConfigError`,
which names the field or file and says what would be valid; the CLI prints it as one line.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import difflib
import functools
import inspect
import json
import math
import re
import textwrap
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import yaml

from grpo_lm.errors import ConfigError
from grpo_lm.trl_options import UNIMPLEMENTED, UNIMPLEMENTED_VALUES, changes_nothing, why_not

T = TypeVar("T")


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """Map each field of a dataclass to the docstring written under it in the class body.

    Cached: reading and parsing the source is most of the cost of building a parser.
    """
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        body = tree.body[0].body  # type: ignore[attr-defined]
        for node, nxt in zip(body, body[1:]):
            if (
                isinstance(node, ast.AnnAssign)
                and isinstance(node.target, ast.Name)
                and isinstance(nxt, ast.Expr)
                and isinstance(nxt.value, ast.Constant)
                and isinstance(nxt.value.value, str)
            ):
                docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


SECTION = re.compile(r"\s*#\s*---\s*(?P<title>.+?)\s*---\s*$")
"""A section comment in a config class body, ``# --- Title ---``: the fields below it, up to the next one, are one --help group."""


@functools.cache
def field_sections(cls: type) -> dict[str, str]:
    """Map each field of a dataclass to the title of the section comment above it in its class body.

    Sections live beside the fields they head, so a field added to a config lands in its group with
    no list to keep in step; a field above every section comment (or in a class with none) is left out.
    """
    sections: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        source = textwrap.dedent(inspect.getsource(klass))
        titles = {i + 1: m["title"] for i, line in enumerate(source.splitlines()) if (m := SECTION.match(line))}
        for node in ast.parse(source).body[0].body:  # type: ignore[attr-defined]
            if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
                above = [line for line in titles if line < node.lineno]
                if above:
                    sections[node.target.id] = titles[max(above)]
    return sections


def _describe(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin is typing.Literal:
        return " | ".join(str(a) for a in typing.get_args(tp))
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in typing.get_args(tp))
    if origin is list:
        return f"list of {_describe(typing.get_args(tp)[0])}"
    if origin is dict or tp is dict:
        return "mapping"
    if tp is type(None):
        return "null"
    return getattr(tp, "__name__", str(tp))


def coerce(name: str, value: Any, tp: Any) -> Any:
    """Convert ``value`` (from YAML or a flag string) to the annotated type ``tp``, or raise."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    bad = ConfigError(f"{name}: expected {_describe(tp)}, got {value!r}")
    if origin in (typing.Union, types.UnionType):
        if value is None or (isinstance(value, str) and value.lower() in ("none", "null")):
            if type(None) in args:
                return None
        for arg in args:
            if arg is type(None):
                continue
            try:
                return coerce(name, value, arg)
            except ConfigError:
                continue
        raise bad
    if origin is typing.Literal:
        for arg in args:
            if value == arg or (isinstance(value, str) and str(arg) == value):
                return arg
        if value in UNIMPLEMENTED_VALUES.get(name, ()):
            raise ConfigError(f"{name}: '{value}' is a TRL variant that grpo-lm does not implement; choose {', '.join(map(str, args))}")
        raise ConfigError(f"{name}: must be one of {', '.join(map(str, args))}; got {value!r}")
    if origin is list:
        if isinstance(value, str):
            value = [v.strip() for v in value.split(",") if v.strip()] if value.strip() else []
        if not isinstance(value, (list, tuple)):
            raise bad
        return [coerce(name, v, args[0]) for v in value]
    if origin is dict or tp is dict:
        if isinstance(value, str):
            try:
                value = json.loads(value) if value.strip() else {}
            except json.JSONDecodeError as exc:
                raise ConfigError(f"{name}: expected a JSON object such as '{{\"k\": 1}}' ({exc.msg})") from None
        if not isinstance(value, dict):
            raise bad
        return dict(value)
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "1", "yes", "on"):
            return True
        if isinstance(value, str) and value.lower() in ("false", "0", "no", "off"):
            return False
        raise ConfigError(f"{name}: expected true or false, got {value!r}")
    if tp is int:
        if isinstance(value, bool):
            raise bad
        if isinstance(value, int):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        if isinstance(value, str):
            try:
                return int(value)
            except ValueError:
                try:
                    f = float(value)
                except ValueError:
                    raise bad from None
                if f.is_integer():
                    return int(f)
        raise bad
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float, str)):
            raise bad
        try:
            number = float(value)
        except (ValueError, OverflowError):
            raise bad from None
        if not math.isfinite(number):
            # No option means anything at NaN or inf, and a NaN compares false with every bound.
            raise ConfigError(f"{name}: expected a finite number, got {value!r}")
        return number
    if tp is str:
        if isinstance(value, (str, int, float)) and not isinstance(value, bool):
            return str(value)
        raise bad
    return value


def unknown_option(key: str, valid: list[str], where: str) -> ConfigError:
    """The one-line error for a name that is not an option: a TRL option grpo-lm does not implement, or a likely typo."""
    if key in UNIMPLEMENTED:
        return ConfigError(f"{key}: a TRL GRPOConfig option that grpo-lm does not take ({why_not(key)}); remove it "
                           f"(it is accepted only at TRL's default, {UNIMPLEMENTED[key]!r})")
    close = difflib.get_close_matches(key, valid, n=1, cutoff=0.6)
    hint = f"; did you mean '{close[0]}'?" if close else "; run with --help to list the options"
    return ConfigError(f"{where}: unknown option {key!r}{hint}")  # repr: a key with a newline stays on one line


def load_yaml(path: str | Path) -> dict[str, Any]:
    """Read a YAML mapping of option names to values; errors name the file."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"--config: no such file '{p}'")
    try:
        data = yaml.safe_load(p.read_text(encoding="utf-8"))
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{p}: not UTF-8 text (byte {exc.start}); save it as UTF-8") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(exc, "problem", None) or "invalid YAML"
        raise ConfigError(f"{p}: malformed YAML{where}: {problem}") from None
    except ValueError as exc:  # a scalar YAML cannot convert, e.g. an integer past Python's 4300-digit limit
        raise ConfigError(f"{p}: malformed YAML: {str(exc).splitlines()[0][:120]}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: expected a mapping of option names to values, got {type(data).__name__}")
    return data


def build_parser(cls: type, prog: str, description: str) -> argparse.ArgumentParser:
    """An argparse parser with one ``--name`` per field, grouped by :func:`field_sections`; every value arrives as a string."""
    # The usage line names the shape, not every option: argparse's own would run to 70 lines before the help.
    parser = argparse.ArgumentParser(prog=prog, description=description, allow_abbrev=False,
                                     usage=f"{prog} [-h] [--config FILE.yaml] [--OPTION VALUE ...]")
    parser.add_argument("--config", metavar="FILE.yaml", default=None, help="YAML file of options; flags given here override it")
    docs = field_docs(cls)
    sections = field_sections(cls)
    hints = typing.get_type_hints(cls)
    groups: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        title = sections.get(f.name)
        if title is not None and title not in groups:
            groups[title] = parser.add_argument_group(title)
        group = groups[title] if title is not None else parser  # a field under no section goes with --config
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        tp = hints[f.name]
        help_text = f"{docs.get(f.name, '')} [{_describe(tp)}; default: {default}]".replace("%", "%%")
        if tp is bool:
            # `--flag` alone means true; `--flag false` is accepted too, as in YAML.
            group.add_argument(f"--{f.name}", nargs="?", const="true", default=argparse.SUPPRESS, metavar="BOOL", help=help_text)
        else:
            group.add_argument(f"--{f.name}", default=argparse.SUPPRESS, metavar=f.name.upper(), help=help_text)
    return parser


def resolve(cls: type[T], yaml_values: dict[str, Any], flag_values: dict[str, Any], yaml_name: str = "config") -> T:
    """Defaults < the class's presets < YAML < flags, each value coerced to its field's type; then the dataclass is built."""
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls) if f.init]
    values: dict[str, Any] = {}
    for key, value in yaml_values.items():
        if key not in hints and changes_nothing(str(key), value):
            continue  # a TRL option at TRL's default: leaving it out changes nothing
        if key not in hints:
            raise unknown_option(str(key), names, yaml_name)
        values[key] = coerce(key, value, hints[key])
    for key, value in flag_values.items():
        values[key] = coerce(key, value, hints[key])
    presets = getattr(cls, "presets", None)
    for key, value in (presets(values) if presets is not None else {}).items():
        if key in hints:
            values.setdefault(key, coerce(key, value, hints[key]))
    return cls(**values)


def _glue_negative_numbers(argv: list[str]) -> list[str]:
    """``--lr -1e-3`` -> ``--lr=-1e-3``: argparse would take ``-1e-3`` for an option."""
    out: list[str] = []
    for token in argv:
        if out and out[-1].startswith("--") and "=" not in out[-1] and len(token) > 1 and token[0] == "-" and (token[1].isdigit() or token[1] == "."):
            out[-1] = f"{out[-1]}={token}"
        else:
            out.append(token)
    return out


def _drop_trl_defaults(extras: list[str]) -> list[str]:
    """Leave out ``--name value`` pairs that give a TRL option grpo-lm does not implement at TRL's default (YAML scalar syntax)."""
    out: list[str] = []
    i = 0
    while i < len(extras):
        token = extras[i]
        name, eq, value = token[2:].partition("=")
        if not eq and i + 1 < len(extras) and not extras[i + 1].startswith("--"):
            value, width = extras[i + 1], 2
        else:
            width = 1
        try:
            parsed = yaml.safe_load(value) if (eq or width == 2) else None
        except yaml.YAMLError:
            parsed = value
        if token.startswith("--") and (eq or width == 2) and changes_nothing(name, parsed):
            i += width
            continue
        out.append(token)
        i += 1
    return out


def parse_args(cls: type[T], argv: list[str] | None, prog: str, description: str) -> T:
    """Parse ``argv`` into ``cls``; raises :class:`ConfigError` for anything a user got wrong."""
    parser = build_parser(cls, prog, description)
    names = [f.name for f in dataclasses.fields(cls) if f.init]

    def fail(message: str) -> typing.NoReturn:
        raise ConfigError(f"command line: {message}")

    parser.error = fail  # type: ignore[method-assign]  # e.g. a flag given without its value
    parsed, extras = parser.parse_known_args(_glue_negative_numbers(list(argv or [])))
    extras = _drop_trl_defaults(extras)
    if extras:
        if extras[0].startswith("--"):
            raise unknown_option(extras[0][2:].split("=")[0], names, "command line")
        raise ConfigError(f"command line: unexpected argument {extras[0]!r}; options are written --name value (see --help)")
    ns = vars(parsed)
    config_path = ns.pop("config")
    yaml_values = load_yaml(config_path) if config_path else {}
    return resolve(cls, yaml_values, ns, yaml_name=str(config_path))
