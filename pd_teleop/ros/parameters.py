"""ROS parameters declared from one table: descriptor, range, unit and validation together.

Each node lists its parameters as ``Param`` rows. ``ParameterTable.declare`` turns them into
``ParameterDescriptor`` s (type from the default, range, read-only, the unit in the
description) and installs one on-set callback that runs each row's ``check`` on every
change, including the values given at start-up (``--params-file``, ``-p``): a refused value
leaves every parameter as it was and the reason names the parameter, the value and the
rule. Accepted changes go to the handlers added with ``on_change``.

The rows are the documentation: ``markdown`` renders them as the README's tables.
"""
import math
from array import array
from dataclasses import dataclass
from typing import Any, Callable, Optional

import numpy as np
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)

from pd_teleop.filter import as_lambda


@dataclass(frozen=True)
class Param:
    """One parameter: name, default (its type is the parameter's), unit, description.

    lo/hi: inclusive bounds of a scalar (put in the descriptor); check: callable(value)
    raising ValueError with the reason; read_only: structural, fixed after start-up;
    dynamic: accept several types (check decides); choices: allowed strings.
    """

    name: str
    default: Any
    description: str
    unit: str = ''
    read_only: bool = False
    lo: Optional[float] = None
    hi: Optional[float] = None
    check: Optional[Callable[[Any], Any]] = None
    dynamic: bool = False
    choices: Optional[tuple] = None
    hint: str = ''          #: added to a refusal of an empty value by ``choices`` (where it came from)

    def descriptor(self):
        text = self.description + (f' [{self.unit}]' if self.unit else '')
        if self.choices:
            text += ' (one of: ' + ', '.join(self.choices) + ')'
        d = ParameterDescriptor(description=text, read_only=self.read_only,
                                dynamic_typing=self.dynamic)
        if self.lo is not None and isinstance(self.default, float):
            d.floating_point_range = [FloatingPointRange(from_value=float(self.lo),
                                                         to_value=float(self.hi), step=0.0)]
        elif self.lo is not None and isinstance(self.default, int) and not isinstance(self.default, bool):
            d.integer_range = [IntegerRange(from_value=int(self.lo), to_value=int(self.hi), step=1)]
        if self.lo is not None:
            d.additional_constraints = f'{self.lo} <= value <= {self.hi}'
        return d

    def validate(self, value):
        """Raise ValueError (with the reason) unless value is acceptable."""
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f'{self.name} must be finite, got {value}')
        if isinstance(value, list) and value and isinstance(value[0], (int, float)):
            if not all(math.isfinite(v) for v in value):
                raise ValueError(f'{self.name} must be finite, got {value}')
        if self.lo is not None and isinstance(value, (int, float)) and not isinstance(value, bool):
            if not (self.lo <= value <= self.hi):
                raise ValueError(f'{self.name} must be in [{self.lo}, {self.hi}] {self.unit}, got {value}')
        if self.choices is not None and value not in self.choices:
            raise ValueError(f'{self.name} must be one of {", ".join(self.choices)}, got '
                             f'{value!r}' + (f' ({self.hint})' if self.hint and value == '' else ''))
        if self.check is not None:
            self.check(value)


def positive(name):
    """check: a finite value > 0."""
    def check(value):
        if not value > 0:
            raise ValueError(f'{name} must be > 0, got {value}')
    return check


def check_lambda(value):
    """check: Lambda as one double or 7 doubles, all finite and > 0 [1/s].

    Integers are refused (``Lambda`` is dynamically typed: an integer array would change
    the parameter's type from double[] for every later reader)."""
    items = value if isinstance(value, (list, tuple)) else [value]
    if not items or any(not isinstance(v, float) for v in items):
        kind = 'integers' if items and all(isinstance(v, int) and not isinstance(v, bool)
                                           for v in items) else 'not numbers'
        shown = items if isinstance(value, (list, tuple)) else value
        raise ValueError(f'Lambda must be a double or a list of 7 doubles (write 1000.0, not '
                         f'1000), got {kind}: {shown}')
    as_lambda(value)


def vector(name, n, lo=None, hi=None, unit='', unit_norm=False):
    """check: n finite values, optionally within [lo, hi] (scalars or (n,) arrays)."""
    def check(value):
        if isinstance(value, (list, tuple)) and any(
                isinstance(v, (bool, str)) or not isinstance(v, (int, float)) for v in value):
            raise ValueError(f'{name} must be {n} numbers, got {list(value)}')
        arr = np.asarray(value, dtype=float)
        if arr.shape != (n,):
            raise ValueError(f'{name} must have {n} values, got {len(value)}')
        if lo is not None and np.any(arr < lo):
            raise ValueError(f'{name} must be >= {lo} {unit}, got {arr.tolist()}')
        if hi is not None and np.any(arr > hi):
            raise ValueError(f'{name} must be <= {np.broadcast_to(hi, (n,)).tolist()} {unit}, '
                             f'got {arr.tolist()}')
        if unit_norm and not np.isclose(np.linalg.norm(arr), 1.0, atol=1e-6):
            raise ValueError(f'{name} must be a unit vector, got {arr.tolist()}')
    return check


def plain(value):
    """A parameter value with arrays as lists (rclpy returns array.array for double[])."""
    return list(value) if isinstance(value, array) else value


class ParameterTable:
    """Declares ``Param`` rows on a node and validates every change against them."""

    def __init__(self, node):
        self.node = node
        self.rows = {}
        self._handlers = []
        node.add_on_set_parameters_callback(self._validate)
        node.add_post_set_parameters_callback(self._changed)

    def declare(self, rows):
        """Declare the rows (start-up overrides are validated too); returns {name: value}."""
        for row in rows:
            self.rows[row.name] = row
        self.node.declare_parameters('', [(r.name, r.default, r.descriptor()) for r in rows])
        return {r.name: self.value(r.name) for r in rows}

    def value(self, name):
        return plain(self.node.get_parameter(name).value)

    def on_change(self, handler):
        """handler({name: value}) after every accepted change of declared parameters."""
        self._handlers.append(handler)

    def _validate(self, params):
        for p in params:
            row = self.rows.get(p.name)
            if row is None:
                continue
            try:
                row.validate(plain(p.value))
            except (ValueError, TypeError) as exc:
                return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _changed(self, params):
        changes = {p.name: plain(p.value) for p in params if p.name in self.rows}
        if changes:
            for handler in self._handlers:
                handler(changes)


def markdown(rows):
    """The rows as a Markdown table (name, type, default, unit, description)."""
    out = ['| parameter | type | default | unit | live | description |',
           '|---|---|---|---|---|---|']
    for r in rows:
        kind = type(r.default).__name__ if not r.dynamic else 'double or double[]'
        if isinstance(r.default, list):
            kind = 'double[]' if not r.default or isinstance(r.default[0], float) else 'string[]'
        elif kind == 'float':
            kind = 'double'
        elif kind == 'int':
            kind = 'integer'
        elif kind == 'str':
            kind = 'string'
        text = r.description + (' (one of ' + ', '.join(f'`{c}`' for c in r.choices) + ')'
                                if r.choices else '')
        if r.lo is not None:
            text += f'; range [{r.lo}, {r.hi}]'
        out.append(f'| `{r.name}` | {kind} | `{r.default}` | {r.unit} | '
                   f'{"no" if r.read_only else "yes"} | {text} |')
    return '\n'.join(out)
