"""Regenerate the parameter tables of docs/nodes.md from the nodes' ``Param`` rows.

    .venv/bin/python tools/gen_docs.py            rewrite the generated blocks in place
    .venv/bin/python tools/gen_docs.py --check    exit 1 (and say which block) if stale
    make docs                                     the same as the first line

Each generated block of docs/nodes.md sits between ``<!-- generated: NAME -->`` and
``<!-- end generated -->``; the text between is ``pd_teleop.ros.parameters.markdown(rows)``
of the rows the node declares (``tables``). Everything else in the page is hand-written.
``test/test_docs.py`` fails when a block differs from what this script writes.
"""
import argparse
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
NODES_MD = ROOT / 'docs' / 'nodes.md'
REGENERATE = '.venv/bin/python tools/gen_docs.py   (or: make docs)'
BLOCK = re.compile(r'(<!-- generated: (?P<name>[\w-]+) -->\n)(?P<body>.*?)(<!-- end generated -->)',
                   re.S)


class _Namespace:
    """Stands in for a node where a row only needs its namespace (``role_rows``)."""

    def __init__(self, namespace):
        self._namespace = namespace

    def get_namespace(self):
        return self._namespace


def node_rows(role):
    """{block name: rows} of every node's parameters, for ``role`` ('local' or 'remote')."""
    from pd_teleop.defaults import URDF
    from pd_teleop.kinematics import ArmKinematics
    from pd_teleop.nodes import channel, controller, phantom_device, sim_device
    from pd_teleop.resources import data_path
    from pd_teleop.ros.rows import role_rows, sim_rows

    effort_limit = ArmKinematics(data_path('urdf', URDF[role])).effort_limit
    role_row = role_rows(_Namespace(f'/{role}'))
    return {
        'controller': role_row + controller.structural_rows(role),
        'controller-live': controller.live_rows(role, effort_limit),
        'controller-link': controller.link_rows(role),
        'simulation': sim_rows(role),
        'sim_device': role_row + sim_device.driver_rows(),
        'phantom_device': role_row + phantom_device.driver_rows(role),
        'channel': channel.channel_rows(),
    }


def role_defaults_table():
    """Markdown table of the rows whose default differs between the two roles."""
    local, remote = node_rows('local'), node_rows('remote')
    out = ['| node table | parameter | `/local` default | `/remote` default |',
           '|---|---|---|---|']
    seen = set()
    for block, rows in local.items():
        for row_l, row_r in zip(rows, remote[block]):
            if row_l.default != row_r.default and row_l.name not in seen:
                seen.add(row_l.name)
                out.append(f'| {block} | `{row_l.name}` | `{row_l.default}` | `{row_r.default}` |')
    return '\n'.join(out)


def tables():
    """{block name: generated Markdown} of every block in docs/nodes.md."""
    from pd_teleop.ros.parameters import markdown
    out = {name: markdown(rows) for name, rows in node_rows('local').items()}
    out['role-defaults'] = role_defaults_table()
    return out


def render(text, generated):
    """``text`` with every generated block replaced; KeyError names an unknown block."""
    def replace(m):
        return m.group(1) + generated[m.group('name')] + '\n' + m.group(4)
    return BLOCK.sub(replace, text)


def stale_blocks(text, generated):
    """Names of the blocks of ``text`` that differ from ``generated`` (or are missing)."""
    found = {m.group('name'): m.group('body') for m in BLOCK.finditer(text)}
    return sorted(name for name in generated if found.get(name) != generated[name] + '\n')


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--check', action='store_true', help='only check; exit 1 if stale')
    args = ap.parse_args(argv)
    text = NODES_MD.read_text()
    generated = tables()
    stale = stale_blocks(text, generated)
    if args.check:
        if stale:
            print(f'{NODES_MD.relative_to(ROOT)}: stale or missing blocks {stale}; '
                  f'regenerate with {REGENERATE}', file=sys.stderr)
            return 1
        return 0
    NODES_MD.write_text(render(text, generated))
    print(f'{NODES_MD.relative_to(ROOT)}: ' + (f'regenerated {stale}' if stale else 'up to date'))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
