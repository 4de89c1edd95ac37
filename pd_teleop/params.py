"""Parameters as data: one declarative table per node, one validation, a typed frozen snapshot.

A ``Row`` says everything about one parameter: its type (that of its default), default,
bounds, unit, whether it is live (``ros2 param set``) or fixed at start-up, what it means and
which part of the program uses it (``consumer``). A node's ``Table`` of rows is the only
source of the ROS declaration and its descriptors (``pd_teleop.ros.parameters``), the one
validation (``Table.check`` and the cross-row ``rules``, at start-up and on every change),
the docs' tables (``Table.markdown``, ``tools/gen_docs.py``) and a typed, frozen snapshot
(``Table.snapshot``) that its consumer receives whole, never one setter per parameter.

Values in a snapshot are Python scalars and tuples (a ROS ``double[]`` is a tuple of
floats). No ROS here: a check is a plain function that raises ValueError naming the
parameter, the value and the rule.
"""
import math
from dataclasses import dataclass, fields, make_dataclass, replace
from typing import Any, Callable, Optional

#: what uses a parameter (the ``consumer`` column of the docs)
CONSUMERS = ('core', 'servo', 'device', 'simulation', 'guard', 'node')
_TYPES = {}   # (table name, fields) -> the snapshot dataclass


@dataclass(frozen=True)
class Row:
    """One parameter (module docstring). default: its type is the parameter's (float, int,
    bool, str, or a tuple of floats or strings: a ROS array); lo/hi: inclusive bounds of a
    number or of each element (hi may be a tuple, per element); positive: each value > 0;
    size: a tuple's length, or the lengths allowed; choices: the strings allowed; scalar_ok: a
    tuple row also takes one number for all (``Lambda``); check: a module-level
    function(name, value) raising ValueError with the reason, for what the fields cannot
    say; hint: added to ``choices``' refusal of an empty string."""

    name: str
    default: Any
    description: str
    unit: str = ''
    live: bool = True
    consumer: str = 'core'
    lo: Optional[float] = None
    hi: Any = None
    positive: bool = False
    size: Any = None
    choices: Optional[tuple] = None
    scalar_ok: bool = False
    check: Optional[Callable[[str, Any], None]] = None
    hint: str = ''

    def __post_init__(self):
        if self.consumer not in CONSUMERS:
            raise ValueError(f'{self.name}: consumer must be one of {CONSUMERS}')
        if isinstance(self.default, list):
            object.__setattr__(self, 'default', tuple(self.default))

    @property
    def kind(self):
        """The ROS type: 'double', 'integer', 'bool', 'string', 'double[]' or 'string[]'."""
        d = self.default
        if isinstance(d, tuple):
            return 'string[]' if d and isinstance(d[0], str) else 'double[]'
        return {bool: 'bool', int: 'integer', float: 'double', str: 'string'}[type(d)]

    @property
    def pytype(self):
        return tuple if isinstance(self.default, tuple) else type(self.default)

    def validate(self, value):
        """The value as the snapshot holds it (a tuple for an array); ValueError with the
        reason unless it is acceptable."""
        name, kind = self.name, self.kind
        if kind == 'double[]':
            if self.scalar_ok:
                _doubles_only(name, value)
            if self.scalar_ok and isinstance(value, float):
                value = (value,) * (max(self.size) if isinstance(self.size, tuple) else self.size)
            if not isinstance(value, (list, tuple)) or any(
                    isinstance(v, bool) or not isinstance(v, (int, float)) for v in value):
                raise ValueError(f'{name} must be numbers, got {value!r}')
            value = tuple(float(v) for v in value)
            sizes = self.size if isinstance(self.size, tuple) else (self.size,)
            if self.size is not None and len(value) not in sizes:
                raise ValueError(f'{name} must have {" or ".join(map(str, sizes))} values, got '
                                 f'{len(value)}')
            if self.scalar_ok and len(value) == 1:
                value = value * max(sizes)
            items = value
        elif kind == 'string[]':
            if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
                raise ValueError(f'{name} must be strings, got {value!r}')
            value, items = tuple(value), ()
        else:
            if kind == 'double' and isinstance(value, int) and not isinstance(value, bool):
                value = float(value)
            if type(value) is not self.pytype:
                raise ValueError(f'{name} must be a {kind}, got {value!r}')
            items = (value,) if kind in ('double', 'integer') else ()
        if any(not math.isfinite(v) for v in items):
            raise ValueError(f'{name} must be finite, got {_plain(value)}')
        his = self.hi if isinstance(self.hi, tuple) else (self.hi,) * len(items)
        for v, hi in zip(items, his):
            if self.positive and not v > 0:
                raise ValueError(f'{name} must be > 0{self._unit}, got {_plain(value)}')
            if (self.lo is not None and v < self.lo) or (hi is not None and v > hi):
                rule = (f'<= {_plain(self.hi)}' if self.lo is None else
                        f'>= {self.lo}' if self.hi is None else f'in [{self.lo}, {_plain(self.hi)}]')
                raise ValueError(f'{name} must be {rule}{self._unit}, got {_plain(value)}')
        if self.choices is not None and value not in self.choices:
            raise ValueError(f'{name} must be one of {", ".join(self.choices)}, got {value!r}'
                             + (f' ({self.hint})' if self.hint and value == '' else ''))
        if self.check is not None:
            self.check(name, value)
        return value

    @property
    def _unit(self):
        return f' [{self.unit}]' if self.unit else ''

    def text(self):
        """The description with its unit and choices (the descriptor's and the docs')."""
        return (self.description + self._unit
                + (' (one of: ' + ', '.join(self.choices) + ')' if self.choices else ''))


def _plain(value):
    """A value as plain numbers (no numpy or tuple reprs in refusals)."""
    return list(value) if isinstance(value, tuple) else value


class Table:
    """A node's rows, its cross-row ``rules`` and its snapshot type (module docstring).

    rules: module-level functions(snapshot) raising ValueError, for what one row cannot say
    (``stall_threshold`` above the servo period, say). ``snapshot`` and ``replace`` run every
    check. A table is picklable (it goes to the site's real-time process with the snapshot).
    """

    def __init__(self, name, rows, rules=()):
        self.name, self.rows = name, {}
        for row in rows:
            if row.name in self.rows:
                raise ValueError(f'{name}: parameter {row.name!r} twice')
            self.rows[row.name] = row
        self.rules, self._type = tuple(rules), None

    def __getstate__(self):
        return {'name': self.name, 'rows': self.rows, 'rules': self.rules, '_type': None}

    def with_rows(self, rows, rules=()):
        """A table with ``rows`` and ``rules`` added (a node's table from shared parts)."""
        return Table(self.name, [*self.rows.values(), *rows], self.rules + tuple(rules))

    def __contains__(self, name):
        return name in self.rows

    @property
    def type(self):
        """The snapshot dataclass (frozen, slots): one per name and fields, so snapshots of two
        equal tables compare equal."""
        if self._type is None:
            key = (self.name, tuple((r.name, r.pytype) for r in self.rows.values()))
            if key not in _TYPES:
                _TYPES[key] = make_dataclass(self.name, list(key[1]), frozen=True, slots=True)
            self._type = _TYPES[key]
        return self._type

    def check(self, name, value):
        """The value of parameter ``name`` as a snapshot holds it; ValueError with the reason."""
        row = self.rows.get(name)
        if row is None:
            raise ValueError(f'{self.name}: unknown parameter {name!r}')
        return row.validate(value)

    def snapshot(self, **values):
        """A snapshot of the defaults with ``values`` in place, every row and rule checked."""
        unknown = set(values) - set(self.rows)
        if unknown:
            raise ValueError(f'{self.name}: unknown parameters {sorted(unknown)}')
        snap = self.type(**{n: r.validate(values.get(n, r.default)) for n, r in self.rows.items()})
        self._rules(snap)
        return snap

    def replace(self, snap, **changes):
        """``snap`` with ``changes`` (checked, the rules too): a new snapshot."""
        new = replace(snap, **{n: self.check(n, v) for n, v in changes.items()})
        self._rules(new)
        return new

    def _rules(self, snap):
        for rule in self.rules:
            rule(snap)

    def markdown(self, names=None):
        """The rows (or those ``names``) as a Markdown table for the docs."""
        out = ['| parameter | type | default | unit | live | used by | description |',
               '|---|---|---|---|---|---|---|']
        for r in self.rows.values():
            if names is not None and r.name not in names:
                continue
            kind = 'double or double[]' if r.scalar_ok else r.kind
            text = r.description + (' (one of ' + ', '.join(f'`{c}`' for c in r.choices) + ')'
                                    if r.choices else '')
            if r.lo is not None and r.hi is not None:
                text += f'; range [{r.lo}, {_plain(r.hi)}]'
            elif r.positive:
                text += '; > 0' + (f', at most {_plain(r.hi)}' if r.hi is not None else '')
            out.append(f'| `{r.name}` | {kind} | `{_plain(r.default)}` | {r.unit} | '
                       f'{"yes" if r.live else "no"} | {r.consumer} | {text} |')
        return '\n'.join(out)


def values_of(snap):
    """{name: value} of a snapshot."""
    return {f.name: getattr(snap, f.name) for f in fields(snap)}


def unit_vector(name, value):
    """check: a vector of length 1 (to 1e-6)."""
    if abs(math.sqrt(sum(v * v for v in value)) - 1.0) > 1e-6:
        raise ValueError(f'{name} must be a unit vector, got {list(value)}')


def _doubles_only(name, value):
    """A ``scalar_ok`` row (dynamically typed in ROS) refuses integers: an integer array would
    change the parameter's type from double[] for every later reader."""
    items = value if isinstance(value, (list, tuple)) else [value]
    if items and all(isinstance(v, int) and not isinstance(v, bool) for v in items):
        raise ValueError(f'{name} must be a double or a list of doubles (write 1000.0, not '
                         f'1000), got integers: {_plain(value)}')
