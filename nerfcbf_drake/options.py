"""Run options declared once: a dataclass field made by `option` carries its help, its choices
and its valid range, and everything else is derived from those declarations.

    @dataclass
    class TeleopConfig:
        duration: float = option(math.inf, help="seconds of simulated time", range="(0, inf]")
        policy: str = option("teleop", help="the nominal command", choices=POLICIES, flag=True)

From the declarations come: the typed YAML loader (`load_yaml`: nested dataclasses, lists,
tuples, Optional, Literal, int/float/bool/str, `.inf`; unknown and duplicate keys refused,
alias expansion bounded, each error one line naming the file and line), the validation of
choices and ranges (`check_options`), the command-line flags (`add_flags` / `apply_flags`) and
the Markdown option tables (`option_rows`). A number without a declared range must be finite;
a range's closed `inf` end admits infinity. Checks that relate two options (a clearance below
the rig's far range) stay in the config's own `validate`.

A flag is `--<field name>` with `_` as `-` (`flag=True`), or the name given (`flag="--d-c"`);
a boolean flag stores the opposite of the field's default, a list of strings is repeatable,
and a list of numbers takes one value per `metavar` entry.
"""

import argparse
import dataclasses
import difflib
import functools
import math
import numbers
import types
import typing
from dataclasses import MISSING, dataclass
from typing import (
    Any,
    Callable,
    Dict,
    Iterable,
    Iterator,
    List,
    Optional,
    Tuple,
    TypeGuard,
    Union,
)

import yaml

from nerfcbf_drake.errors import UserError, one_line

OPTION = "nerfcbf_drake.option"  # The field metadata key of an option's declaration.
# A YAML document may hold at most this many nodes once its aliases are expanded (a
# billion-laughs document holds ~10^9): generous for any config or suite written by hand.
MAX_YAML_NODES = 100_000
MAX_YAML_DEPTH = 64  # Nesting of mappings and lists, aliases followed.


@dataclass(frozen=True)
class Range:
    """An interval of numbers, written as in mathematics: "[0, 1)", "(0, inf]", "[1, 10000]".

    A closed infinite end admits that infinity; an open one does not (the value is finite)."""

    text: str
    lo: float
    hi: float
    lo_closed: bool
    hi_closed: bool

    @classmethod
    def parse(cls, text: str) -> "Range":
        s = text.strip()
        if len(s) < 5 or s[0] not in "[(" or s[-1] not in "])" or "," not in s:
            raise ValueError(f"range {text!r} is not like '[lo, hi)'")
        lo, hi = (float(part) for part in s[1:-1].split(","))
        if not lo <= hi:
            raise ValueError(f"range {text!r} is empty")
        return cls(s, lo, hi, s[0] == "[", s[-1] == "]")

    def __contains__(self, value: object) -> bool:
        if not isinstance(value, numbers.Real) or isinstance(value, bool) or math.isnan(value):
            return False
        v = float(value)
        above = v >= self.lo if self.lo_closed else v > self.lo
        below = v <= self.hi if self.hi_closed else v < self.hi
        return above and below

    def __str__(self) -> str:
        return self.text


@dataclass(frozen=True)
class OptionInfo:
    """What `option` declares beyond the field itself."""

    help: str
    range: Optional[Range] = None
    # Names a str value may take: a `registry.Registry`, a dict's keys or a tuple; read when
    # checked, so a name registered later is accepted. (A `Literal` type names them too.)
    choices: Optional[Iterable[str]] = None
    flag: Union[bool, str] = False  # True: --<field name>; a str: that flag; False: none.
    metavar: Optional[Union[str, Tuple[str, ...]]] = None  # A tuple: one value per entry.
    shown: Optional[str] = None  # The default as the help and the tables word it.
    # Older names of the option: each reads as the option in YAML and as a flag.
    aliases: Tuple[str, ...] = ()


def option(
    default: Any = MISSING,
    *,
    help: str,
    default_factory: Any = MISSING,
    range: Optional[str] = None,
    choices: Optional[Iterable[str]] = None,
    flag: Union[bool, str] = False,
    metavar: Optional[Union[str, Tuple[str, ...]]] = None,
    shown: Optional[str] = None,
    aliases: Tuple[str, ...] = (),
) -> Any:
    """A dataclass field declaring a run option (see the module docstring); `shown` words a
    default that differs between machines (`one per core`); `aliases` are older names that
    read as this option in YAML (giving both is a key given twice) and as flags."""
    info = OptionInfo(
        help, Range.parse(range) if range else None, choices, flag, metavar, shown, tuple(aliases)
    )
    return dataclasses.field(
        default=default, default_factory=default_factory, metadata={OPTION: info}
    )


def info_of(f: dataclasses.Field) -> OptionInfo:
    """The declaration of field `f` (a field made without `option` has only an empty help)."""
    return f.metadata.get(OPTION) or OptionInfo(help="")


# ------------------------------------------------------------------------------------------
# Types.


@functools.lru_cache(maxsize=None)
def hints(schema: type) -> Dict[str, Any]:
    """The resolved type of every field of dataclass `schema` (cached: classes do not change)."""
    return typing.get_type_hints(schema)


def is_dataclass_type(tp: Any) -> TypeGuard[type]:
    """True for a dataclass (the class, not an instance)."""
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _optional_of(tp: Any) -> Optional[Any]:
    """X for Optional[X], else None."""
    if typing.get_origin(tp) in (Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return args[0]
    return None


def type_name(tp: Any) -> str:
    """A short readable name of a field type: `float`, `list of str`, `one of a, b`."""
    inner = _optional_of(tp)
    if inner is not None:
        return f"{type_name(inner)} or null"
    origin = typing.get_origin(tp)
    if origin is typing.Literal:
        return "one of " + ", ".join(str(a) for a in typing.get_args(tp))
    if origin in (list, List):
        return f"list of {type_name(typing.get_args(tp)[0])}"
    if origin in (tuple, Tuple):
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"list of {type_name(args[0])}"
        return f"list of {len(args)} {type_name(args[0])}"
    if is_dataclass_type(tp):
        return "mapping"
    return getattr(tp, "__name__", str(tp))


def _is_number_type(tp: Any) -> bool:
    return tp in (int, float)


# ------------------------------------------------------------------------------------------
# YAML.


class StrictLoader(yaml.SafeLoader):
    """PyYAML's SafeLoader that composes node graphs only: `load_yaml` converts the nodes
    itself, so aliases are never expanded beyond what the schema reads (and that is
    bounded), and a mapping's keys are checked (unknown, repeated) with their line numbers."""


# The scalar tags a config may hold (resolved from plain text, or written out, or "!" for a
# quoted string); any other (python/object, a custom one) is refused, never constructed.
_PLAIN_TAGS = {"!"} | {
    f"tag:yaml.org,2002:{t}" for t in ("str", "int", "float", "bool", "timestamp")
}

_COLLECTION_TAGS = {"tag:yaml.org,2002:seq", "tag:yaml.org,2002:map"}


def _where(path: str, node: yaml.Node) -> str:
    return f"{path}, line {node.start_mark.line + 1}"


class _Converter:
    """Turns composed YAML nodes into typed values; errors name the file, line and key."""

    def __init__(self, path: str, loader: StrictLoader, what: str):
        self.path = path
        self.loader = loader
        self.what = what  # "config file", "suite file": how messages name the file.
        self.nodes = 0
        self.key_line = 1  # The line of the mapping key whose value is being read.

    def fail(self, node: yaml.Node, key: str, what: str) -> UserError:
        named = f"key '{key}': " if key else ""
        return UserError(f"bad {self.what} {_where(self.path, node)}: {named}{what}")

    def convert(self, node: yaml.Node, tp: Any, key: str, current: Any, depth: int = 0) -> Any:
        self.nodes += 1
        if self.nodes > MAX_YAML_NODES or depth > MAX_YAML_DEPTH:
            # An aliased node keeps the line of its anchor: name the key being read instead.
            raise UserError(
                f"bad {self.what} {self.path}, line {self.key_line}: key '{key}': the "
                f"document expands to more than {MAX_YAML_NODES} values or {MAX_YAML_DEPTH} "
                "levels (an alias bomb?)"
            )
        if not isinstance(node, yaml.ScalarNode) and node.tag not in _COLLECTION_TAGS:
            raise self.fail(node, key, f"tag {node.tag} is not supported")
        inner = _optional_of(tp)
        if inner is not None:
            if self._is_null(node):
                return None
            return self.convert(node, inner, key, current, depth)
        origin = typing.get_origin(tp)
        if is_dataclass_type(tp):
            return self.dataclass(node, tp, key, current, depth)
        if origin in (list, List, tuple, Tuple):
            return self.sequence(node, tp, key, depth)
        if origin is typing.Literal:
            value = self.scalar(node, str, key)
            if value not in typing.get_args(tp):
                raise self.fail(node, key, f"{value!r} is not {type_name(tp)}")
            return value
        if tp in (int, float, bool, str):
            return self.scalar(node, tp, key)
        raise self.fail(node, key, f"cannot read a value of type {tp!r}")

    def _is_null(self, node: yaml.Node) -> bool:
        return isinstance(node, yaml.ScalarNode) and node.tag == "tag:yaml.org,2002:null"

    def scalar(self, node: yaml.Node, tp: type, key: str) -> Any:
        if not isinstance(node, yaml.ScalarNode):
            kind = "a mapping" if isinstance(node, yaml.MappingNode) else "a list"
            raise self.fail(node, key, f"expected {type_name(tp)}, got {kind}")
        if self._is_null(node):
            raise self.fail(node, key, f"expected {type_name(tp)}, got null")
        if node.tag not in _PLAIN_TAGS:
            raise self.fail(node, key, f"tag {node.tag} is not supported")
        if tp is str:  # The text as written: `mapping: off`, `description: 2021` are names.
            return node.value
        try:
            value = self.loader.construct_object(node, deep=True)
        except (yaml.YAMLError, ValueError, OverflowError) as e:  # `!!float x`, a bad date.
            raise self.fail(node, key, one_line(getattr(e, "problem", None) or e)) from None
        if tp is float and isinstance(value, str) and node.style is None:
            # YAML 1.2 reads 3.6e6 as a number (PyYAML's 1.1 as text), JSON writes Infinity.
            try:
                return float(value)
            except ValueError:
                pass
        if tp is float and isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, tp) and not (tp is int and isinstance(value, bool)):
            return value
        raise self.fail(node, key, f"expected {type_name(tp)}, got {node.value!r}")

    def sequence(self, node: yaml.Node, tp: Any, key: str, depth: int) -> Any:
        if not isinstance(node, yaml.SequenceNode):
            got = "a mapping" if isinstance(node, yaml.MappingNode) else repr(node.value)
            raise self.fail(node, key, f"expected {type_name(tp)}, got {got}")
        args = typing.get_args(tp)
        if typing.get_origin(tp) in (list, List):
            item_types = [args[0]] * len(node.value)
        elif len(args) == 2 and args[1] is Ellipsis:
            item_types = [args[0]] * len(node.value)
        else:
            if len(node.value) != len(args):
                raise self.fail(node, key, f"expected {type_name(tp)}, got {len(node.value)}")
            item_types = list(args)
        item_default = args[0]() if args and is_dataclass_type(args[0]) else None
        values = [
            self.convert(item, item_tp, f"{key}[{i}]", item_default, depth + 1)
            for i, (item, item_tp) in enumerate(zip(node.value, item_types))
        ]
        return values if typing.get_origin(tp) in (list, List) else tuple(values)

    def dataclass(self, node: yaml.Node, tp: type, key: str, current: Any, depth: int) -> Any:
        if not isinstance(node, yaml.MappingNode):
            got = "a list" if isinstance(node, yaml.SequenceNode) else repr(node.value)
            raise self.fail(node, key, f"expected a mapping of {tp.__name__}'s keys, got {got}")
        fields = {f.name: f for f in dataclasses.fields(tp)}
        aliases = {a: f.name for f in fields.values() for a in info_of(f).aliases}
        field_types = hints(tp)
        result = dataclasses.replace(current) if current is not None else tp()
        seen: Dict[str, yaml.Node] = {}
        for key_node, value_node in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":  # Its expansion is not bounded.
                raise UserError(
                    f"bad {self.what} {_where(self.path, key_node)}: merge keys (<<) are "
                    "not supported; write the keys out"
                )
            name = self.scalar(key_node, str, key) if key_node.tag.endswith(":str") else None
            name = aliases.get(name, name) if name is not None else None
            dotted = f"{key}.{name}" if key else str(name)
            if name is None or name not in fields:
                shown = name if name is not None else key_node.value
                close = difflib.get_close_matches(str(shown), list(fields), n=1)
                hint = f"did you mean '{close[0]}'?" if close else "keys: " + ", ".join(fields)
                raise UserError(
                    f"bad {self.what} {_where(self.path, key_node)}: unknown key "
                    f"'{(key + '.') if key else ''}{shown}' of {tp.__name__} ({hint})"
                )
            if name in seen:
                raise UserError(
                    f"bad {self.what} {_where(self.path, key_node)}: key '{dotted}' given "
                    f"twice (first at line {seen[name].start_mark.line + 1})"
                )
            seen[name] = key_node
            self.key_line = key_node.start_mark.line + 1
            value = self.convert(
                value_node, field_types[name], dotted, getattr(result, name), depth + 1
            )
            setattr(result, name, value)
        return result


def load_yaml(
    schema: type,
    path: Any = None,
    *,
    text: Optional[str] = None,
    defaults: Any = None,
    what: str = "config file",
) -> Any:
    """Reads an instance of dataclass `schema` from the YAML file `path` (or from `text`, then
    named `path` in messages), starting from `defaults` (default: `schema()`): a key absent
    keeps its default, also inside nested dataclasses. `what` names the file in messages.

    Raises:
        UserError: one line naming the file, the line and the key: the file is missing or not
            YAML, a key is unknown or given twice, a value has the wrong type, or the
            document's aliases expand past MAX_YAML_NODES.
    """
    name = str(path) if path is not None else "<text>"
    if text is None:
        try:
            with open(path, encoding="utf-8") as f:
                text = f.read()
        except FileNotFoundError:
            raise UserError(f"{what} {name} not found") from None
        except IsADirectoryError:
            raise UserError(f"{what} {name} is a directory, not a YAML file") from None
        except (OSError, UnicodeDecodeError) as e:
            raise UserError(f"{what} {name} cannot be read: {one_line(e)}") from None
    loader = StrictLoader(text)
    try:
        node = loader.get_single_node()
        current = defaults if defaults is not None else schema()
        if node is None or (isinstance(node, yaml.ScalarNode) and node.value == ""):
            return dataclasses.replace(current)  # An empty file: the defaults.
        return _Converter(name, loader, what).convert(node, schema, "", current)
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        line = f", line {mark.line + 1}" if mark is not None else ""
        problem = "; ".join(p for p in (e.context, e.problem) if p) or one_line(e)
        raise UserError(f"bad {what} {name}{line}: {problem}") from None
    except yaml.YAMLError as e:  # A scalar its tag cannot construct, a stream error.
        raise UserError(f"bad {what} {name}: {one_line(e)}") from None
    finally:
        loader.dispose()


class _FlowDumper(yaml.SafeDumper):
    """Lists of numbers and strings on one line, mappings as blocks (Drake's layout)."""


def _represent_list(dumper: yaml.SafeDumper, data: list) -> yaml.Node:
    flow = all(not isinstance(v, (dict, list)) for v in data)
    return dumper.represent_sequence("tag:yaml.org,2002:seq", data, flow_style=flow)


_FlowDumper.add_representer(list, _represent_list)


def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def dump_yaml(config: Any) -> str:
    """YAML text of dataclass `config` that `load_yaml` reads back to an equal config."""
    return yaml.dump(_plain(config), Dumper=_FlowDumper, sort_keys=False)


# ------------------------------------------------------------------------------------------
# Validation.


def _choice_names(choices: Iterable[str]) -> List[str]:
    return list(getattr(choices, "names", None) or choices)


def check_choice(key: str, value: Any, info: OptionInfo, tp: Any) -> None:
    """Raises `UserError` unless str `value` is one of the option's choices."""
    if info.choices is not None:
        check = getattr(info.choices, "check", None)
        if check is not None:  # A registry words its own message.
            check(value)
            return
        names = _choice_names(info.choices)
    elif typing.get_origin(tp) is typing.Literal:
        names = list(typing.get_args(tp))
    else:
        return
    if value not in names:
        raise UserError(f"{key} must be one of {', '.join(names)}, got {value!r}")


def check_number(key: str, value: Any, range_: Optional[Range], integer: bool = False) -> None:
    """Raises `UserError` unless `value` is a number (an integer if `integer`) in `range_`
    (no range: any finite number)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise UserError(f"{key} must be {'an integer' if integer else 'a number'}, got {value!r}")
    if integer and not isinstance(value, numbers.Integral):
        raise UserError(f"{key} must be an integer, got {value!r}")
    if range_ is None:
        if not math.isfinite(value):
            raise UserError(f"{key} must be a finite number, got {value}")
    elif value not in range_:
        raise UserError(f"{key} must lie in {range_}, got {value}")


def _check_value(key: str, value: Any, tp: Any, info: OptionInfo) -> None:
    inner = _optional_of(tp)
    if inner is not None:
        if value is not None:
            _check_value(key, value, inner, info)
        return
    origin = typing.get_origin(tp)
    if is_dataclass_type(tp):
        if not isinstance(value, tp):
            raise UserError(f"{key} must be a {tp.__name__}, got {value!r}")
        check_options(value, key + ".")
    elif origin in (list, List, tuple, Tuple):
        if not isinstance(value, (list, tuple)):
            raise UserError(f"{key} must be a list, got {value!r}")
        args = typing.get_args(tp)
        for i, item in enumerate(value):
            item_tp = args[0] if origin in (list, List) or args[-1] is Ellipsis else args[i]
            _check_value(f"{key}[{i}]", item, item_tp, info)
    elif _is_number_type(tp):
        check_number(key, value, info.range, integer=tp is int)
    elif tp is bool:
        if not isinstance(value, bool):
            raise UserError(f"{key} must be true or false, got {value!r}")
    elif tp is str or origin is typing.Literal:
        if not isinstance(value, str):
            raise UserError(f"{key} must be a string, got {value!r}")
        check_choice(key, value, info, tp)


def required(value: Optional[float], key: str) -> float:
    """`value`, an Optional option that must be set by now (a default resolved from
    elsewhere, e.g. the robot's d_c); ValueError naming `key` when it is still None."""
    if value is None:
        raise ValueError(f"{key} is not set (null is resolved from the run's robot first)")
    return float(value)


def check_options(config: Any, prefix: str = "") -> Any:
    """Checks every option of dataclass `config` against its declaration (type, choices,
    range; nested configs and lists of them too) and returns `config`.

    Raises:
        UserError: one line naming the dotted key (`cbf.batch_size`) and the value.
    """
    types_ = hints(type(config))  # type: ignore[arg-type]  # A class is hashable.
    for f in dataclasses.fields(config):
        _check_value(prefix + f.name, getattr(config, f.name), types_[f.name], info_of(f))
    return config


# ------------------------------------------------------------------------------------------
# Walking a schema: every option's dotted key, type, default and declaration.


@dataclass(frozen=True)
class OptionSpec:
    """One option of a schema: `key` is its dotted YAML path (`cbf.d_c`; `script[].start`)."""

    key: str
    type: Any
    default: Any
    info: OptionInfo

    @property
    def name(self) -> str:
        """The field's own name (the last part of `key`)."""
        return self.key.rsplit(".", 1)[-1]

    @property
    def flag(self) -> Optional[str]:
        """Its command-line flag, or None."""
        if self.info.flag is True:
            return "--" + self.name.replace("_", "-")
        return self.info.flag or None


def _default_of(f: dataclasses.Field, owner_default: Any) -> Any:
    if owner_default is not None:
        return getattr(owner_default, f.name)
    if f.default is not MISSING:
        return f.default
    if f.default_factory is not MISSING:
        return f.default_factory()
    return MISSING


def walk(schema: type, prefix: str = "", default: Any = None) -> Iterator[OptionSpec]:
    """Every option of `schema`, depth first: a nested dataclass (or a list of them) is
    listed itself and then its own options (`run`, then `run.dynamics`, ...)."""
    default = default if default is not None else schema()
    types_ = hints(schema)
    for f in dataclasses.fields(schema):
        tp = types_[f.name]
        spec = OptionSpec(prefix + f.name, tp, _default_of(f, default), info_of(f))
        yield spec
        inner = _optional_of(tp)
        if is_dataclass_type(tp):
            yield from walk(tp, spec.key + ".", spec.default)
        elif is_dataclass_type(inner):  # Optional: a null default lists the class's defaults.
            yield from walk(inner, spec.key + ".", spec.default)
        elif typing.get_origin(tp) in (list, List) and dataclasses.is_dataclass(
            typing.get_args(tp)[0]
        ):
            yield from walk(typing.get_args(tp)[0], spec.key + "[].")


def is_group(spec: OptionSpec) -> bool:
    """True for a nested dataclass or a list of them (its options are listed after it)."""
    tp = spec.type
    return (
        is_dataclass_type(tp)
        or is_dataclass_type(_optional_of(tp))
        or (typing.get_origin(tp) in (list, List) and is_dataclass_type(typing.get_args(tp)[0]))
    )


# ------------------------------------------------------------------------------------------
# Command-line flags.


@dataclass(frozen=True)
class FlagBinding:
    """A flag added to a parser and the option it sets: `dest` on the parsed namespace, `key`
    the dotted path in the config the parser fills."""

    flag: str
    dest: str
    key: str


def _flag_kwargs(spec: OptionSpec) -> Dict[str, Any]:
    tp, info = spec.type, spec.info
    notes = [f"default: {default_text(spec)}"] if default_text(spec) else []
    if info.range is not None:
        notes.append(f"in {info.range}")
    shown = f" ({'; '.join(notes)})" if notes else ""
    kwargs: Dict[str, Any] = {"help": info.help + shown, "default": None}
    if tp is bool:
        kwargs["action"] = "store_false" if spec.default else "store_true"
        kwargs["help"] = info.help
        return kwargs
    origin = typing.get_origin(tp)
    item = typing.get_args(tp)[0] if origin in (list, List) else tp
    item = _optional_of(item) or item  # A flag gives a value, never null.
    if origin in (list, List):
        if isinstance(info.metavar, tuple):
            kwargs["nargs"] = len(info.metavar)
        else:
            kwargs["action"] = "append"
            kwargs["help"] += " (repeatable)"
    if info.metavar is not None:
        kwargs["metavar"] = info.metavar
    elif info.choices is None and typing.get_origin(item) is not typing.Literal:
        kwargs["metavar"] = spec.name.upper()
    if item in (int, float):
        kwargs["type"] = item
    elif info.choices is not None:
        kwargs["choices"] = info.choices  # A registry: names registered later count too.
        if hasattr(info.choices, "help_text"):
            kwargs["help"] += ": " + info.choices.help_text()
    elif typing.get_origin(item) is typing.Literal:
        kwargs["choices"] = typing.get_args(item)
    return kwargs


def add_flags(
    parser: argparse.ArgumentParser,
    schema: type,
    prefix: str = "",
    *,
    keys: Optional[Callable[[OptionSpec], bool]] = None,
    default: Any = None,
) -> List[FlagBinding]:
    """Adds the flag of every flagged option of `schema` (those `keys` accepts) to `parser`;
    `prefix` is the schema's dotted place in the config the flags fill (`run.`)."""
    bindings = []
    for spec in walk(schema, prefix, default):
        if spec.flag is None or (keys is not None and not keys(spec)):
            continue
        dest = spec.key.replace(".", "__")
        kwargs = _flag_kwargs(spec)
        kwargs["help"] = kwargs["help"].replace("%", "%%")  # argparse formats help with %.
        if spec.info.aliases:
            kwargs["help"] += " (also " + ", ".join(_alias_flags(spec)) + ")"
        parser.add_argument(spec.flag, *_alias_flags(spec), dest=dest, **kwargs)
        bindings.append(FlagBinding(spec.flag, dest, spec.key))
    return bindings


def _alias_flags(spec: OptionSpec) -> List[str]:
    return ["--" + a.replace("_", "-") for a in spec.info.aliases]


def apply_flags(args: argparse.Namespace, config: Any, bindings: Iterable[FlagBinding]) -> Any:
    """Sets on `config` every option whose flag was given; returns `config`."""
    for b in bindings:
        value = getattr(args, b.dest)
        if value is None:
            continue
        *owners, name = b.key.split(".")
        target = config
        for owner in owners:
            target = getattr(target, owner)
        setattr(target, name, list(value) if isinstance(value, (list, tuple)) else value)
    return config


# ------------------------------------------------------------------------------------------
# Markdown.


def format_value(value: Any) -> str:
    """A default as a YAML reader writes it: `.inf`, `true`, `[1, 2]`, `''`."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float) and math.isinf(value):
        return ".inf" if value > 0 else "-.inf"
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(format_value(v) for v in value) + "]"
    if value == "":
        return "''"
    if value is None:
        return "null"
    return str(value)


def default_text(spec: OptionSpec) -> str:
    """The option's default as the help and the tables show it ('' for an empty one)."""
    if spec.info.shown is not None:
        return spec.info.shown
    if spec.default in (MISSING, "", [], ()) or is_group(spec):
        return ""
    return format_value(spec.default)


def allowed(spec: OptionSpec) -> str:
    """The option's type with its choices or range, as the tables show them: `float in
    [0, 1)`, `one of a, b`, `list of float (finite)`, `mapping`."""
    tp = spec.type
    listed = typing.get_origin(tp) in (list, List)
    item = typing.get_args(tp)[0] if listed else tp
    base = _optional_of(item) or item
    names = (
        _choice_names(spec.info.choices)
        if spec.info.choices is not None
        else list(typing.get_args(base))
        if typing.get_origin(base) is typing.Literal
        else None
    )
    if names is not None:
        text = "one of " + ", ".join(names)
    elif base in (int, float):
        rng = spec.info.range
        text = f"{base.__name__} in {rng}" if rng is not None else f"{base.__name__} (finite)"
    elif typing.get_origin(base) in (tuple, Tuple):
        rng = spec.info.range
        text = type_name(base) + (f" in {rng}" if rng is not None else "")
    else:
        text = type_name(base)
    if _optional_of(item) is not None:
        text += " or null"
    if not listed:
        return text
    return "list, each " + text if names is not None else "list of " + text


def markdown_cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")
