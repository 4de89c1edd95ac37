"""A node's ``pd_teleop.params.Table`` declared on it: descriptors, one validation, a snapshot.

``NodeParameters(node, table)`` declares the rows (type from the default, range, read-only
unless live, unit and choices in the description) and one on-set callback: every change,
the start-up values (``--params-file``, ``-p``) included, is checked by the table (row,
then rules) and by the node's vetoes (the guard); a refused change leaves every parameter
as it was, with the reason. After an accepted change ``snapshot`` is the new snapshot, and
each ``on_change`` listener gets it with the changed names.
"""
import difflib
from array import array

from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)

from rclpy.exceptions import ParameterNotDeclaredException

from pd_teleop.params import values_of


def unknown_text(node, names):
    """'unknown parameter 'k' (did you mean 'k_p' or 'k_o'?)' for the undeclared ``names``."""
    known = list(node.get_parameters_by_prefix(''))
    hints = []
    for n in names:
        near = difflib.get_close_matches(n, known, n=2, cutoff=0.5)
        hints.append(f"'{n}'" + (f" (did you mean {' or '.join(map(repr, near))}?)" if near else ''))
    return f'{node.get_name()}: unknown parameter ' + ', '.join(hints)


def from_ros(value):
    """A parameter value as a table holds it (rclpy gives arrays as ``array.array``)."""
    return tuple(value) if isinstance(value, (array, list)) else value


def descriptor(row):
    """The ``ParameterDescriptor`` of a row."""
    d = ParameterDescriptor(description=row.text(), read_only=not row.live,
                            dynamic_typing=row.scalar_ok)
    lo = row.lo if row.lo is not None else (0.0 if row.positive else None)
    hi = row.hi
    if lo is not None and hi is not None and not isinstance(hi, tuple):
        if isinstance(row.default, float):
            d.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi),
                                                         step=0.0)]
        elif isinstance(row.default, int) and not isinstance(row.default, bool):
            d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
        d.additional_constraints = f'{lo} <= value <= {hi}' + (', > 0' if row.positive else '')
    elif row.positive:
        d.additional_constraints = 'every value > 0'
    return d


class NodeParameters:
    """The table's rows on ``node`` (module docstring)."""

    def __init__(self, node, table):
        self.node, self.table = node, table
        self.snapshot = None           #: the current snapshot (None until ``start``)
        self._listeners, self._vetoes = [], []
        node.add_on_set_parameters_callback(self._on_set)
        node.add_post_set_parameters_callback(self._post_set)
        atomically = node.set_parameters_atomically     # the parameter service's path

        def named(parameters):                           # rclpy's refusal names nothing
            unknown = [p.name for p in parameters if not node.has_parameter(p.name)]
            if unknown:
                raise ParameterNotDeclaredException(unknown_text(node, unknown))
            return atomically(parameters)
        node.set_parameters_atomically = named

    def declare(self, table=None, names=None):
        """Declare the rows of ``table`` (default: this one; it becomes this one) not declared
        yet, or only those ``names``; returns {name: value} of every row declared so far."""
        if table is not None:
            self.table = table
        rows = [r for r in self.table.rows.values() if not self.node.has_parameter(r.name)
                and (names is None or r.name in names)]
        self.node.declare_parameters('', [(r.name, list(r.default) if isinstance(r.default, tuple)
                                           else r.default, descriptor(r)) for r in rows])
        return {n: self.table.check(n, from_ros(self.node.get_parameter(n).value))
                for n in self.table.rows if self.node.has_parameter(n)}

    def start(self):
        """The first snapshot, of every declared value (ValueError with the reason)."""
        self.snapshot = self.table.snapshot(**self.declare())
        return self.snapshot

    def on_change(self, listener):
        """listener(snapshot, {name: value}) after every accepted change."""
        self._listeners.append(listener)

    def veto(self, check):
        """check(candidate snapshot, {name: value}) -> reason, or None to accept."""
        self._vetoes.append(check)

    def _changes(self, params):
        return {p.name: from_ros(p.value) for p in params if p.name in self.table}

    def _on_set(self, params):
        changes = self._changes(params)
        try:
            if self.snapshot is None:                      # start-up: row by row
                for name, value in changes.items():
                    self.table.check(name, value)
                return SetParametersResult(successful=True)
            candidate = self.table.replace(self.snapshot, **changes)
        except (ValueError, TypeError) as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        for check in self._vetoes:
            reason = check(candidate, changes)
            if reason:
                return SetParametersResult(successful=False, reason=reason)
        return SetParametersResult(successful=True)

    def _post_set(self, params):
        changes = self._changes(params)
        if self.snapshot is None or not changes:
            return
        self.snapshot = self.table.replace(self.snapshot, **changes)
        for listener in self._listeners:
            listener(self.snapshot, changes)

    def values(self):
        """{name: value} of the current snapshot."""
        return values_of(self.snapshot)
