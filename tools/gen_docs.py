"""Regenerate the parameter tables of docs/nodes.md from the nodes' parameter tables.

    .venv/bin/python tools/gen_docs.py            rewrite the generated blocks in place
    .venv/bin/python tools/gen_docs.py --check    exit 1 (and say which block) if stale
    make docs                                     the same as the first line

Each generated block of docs/nodes.md sits between ``<!-- generated: NAME -->`` and
``<!-- end generated -->``; the text between is ``Table.markdown`` of the rows the node
declares (``tables``), the controller's in three parts. Everything else in the page is
hand-written.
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


def node_tables(role):
    """{block name: (table, row names or None for all)} of every node, for ``role``."""
    from pd_teleop.defaults import URDF
    from pd_teleop.kinematics import ArmKinematics
    from pd_teleop.nodes.phantom_device import phantom_device_table
    from pd_teleop.nodes.sim_device import sim_device_table
    from pd_teleop.nodes.viewer import viewer_table
    from pd_teleop.resources import data_path
    from pd_teleop.site_params import LINK_ROWS, controller_table, simulation_rows

    c = controller_table(role, ArmKinematics(data_path('urdf', URDF[role])).effort_limit)
    sim = {r.name for r in simulation_rows(role)}
    emulated = [n for n in c.rows if n.startswith('emulated_')]
    site = [n for n in c.rows if n not in sim and n not in LINK_ROWS and n not in emulated]
    return {
        'controller': (c, [n for n in site if not c.rows[n].live]),
        'controller-live': (c, [n for n in site if c.rows[n].live]),
        'controller-link': (c, list(LINK_ROWS)),
        'controller-emulation': (c, emulated),
        'simulation': (c, [n for n in c.rows if n in sim]),
        'sim_device': (sim_device_table(role), [n for n in sim_device_table(role).rows
                                                if n not in sim]),
        'phantom_device': (phantom_device_table(role), None),
        'viewer': (viewer_table(), None),
    }


def _plain(v):
    return list(v) if isinstance(v, tuple) else v


def role_defaults_table():
    """Markdown table of the rows whose default differs between the two roles."""
    local, remote = node_tables('local'), node_tables('remote')
    out = ['| node table | parameter | `/local` default | `/remote` default |',
           '|---|---|---|---|']
    seen = set()
    for block, (table, names) in local.items():
        other = remote[block][0]
        for name in names or table.rows:
            a, b = table.rows[name].default, other.rows[name].default
            if a != b and name not in seen:
                seen.add(name)
                out.append(f'| {block} | `{name}` | `{_plain(a)}` | `{_plain(b)}` |')
    return '\n'.join(out)


def tables():
    """{block name: generated Markdown} of every block in docs/nodes.md."""
    out = {name: table.markdown(names) for name, (table, names) in node_tables('local').items()}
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
