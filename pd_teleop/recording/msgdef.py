"""Complete ROS 2 message definitions in the ``ros2msg`` schema encoding of rosbag2's MCAP.

The definition of ``pkg/msg/Type`` is its ``.msg`` text followed, for every message type it
uses (recursively, each once), by a line of 80 ``=``, a line ``MSG: dep_pkg/msg/DepType``
and that type's ``.msg`` text: rosbag2's ``docs/message_definition_encoding.md``. The
``.msg`` files are looked up in ``<prefix>/share/<pkg>/msg/`` for every prefix of
``AMENT_PREFIX_PATH`` (a sourced ROS install or workspace) and for ``sys.prefix`` (the
PyPI wheels install them there).
"""
import os
import re
import sys
from pathlib import Path

SEPARATOR = '=' * 80
PRIMITIVES = {'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16',
              'int32', 'uint32', 'int64', 'uint64', 'string', 'wstring'}
_SUFFIX = re.compile(r'(<=\d+)?(\[[^\]]*\])?$')   # string bound, array suffix


class DefinitionNotFound(LookupError):
    """No .msg file for a type; the message names where it looked."""


def prefixes():
    """Install prefixes to search, in order."""
    out = [Path(p) for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    out.append(Path(sys.prefix))
    return out


def msg_file(type_name):
    """Path of the .msg file of ``pkg/msg/Type``; DefinitionNotFound if there is none."""
    parts = type_name.split('/')
    if len(parts) != 3 or parts[1] != 'msg':
        raise DefinitionNotFound(f'{type_name!r} is not a message type name (pkg/msg/Type)')
    pkg, _, name = parts
    looked = [p / 'share' / pkg / 'msg' / f'{name}.msg' for p in prefixes()]
    for path in looked:
        if path.is_file():
            return path
    raise DefinitionNotFound(f'no message definition for {type_name}; looked in: '
                             + ', '.join(str(p) for p in looked))


def dependencies(text, pkg):
    """Message types (pkg/msg/Type) used by the fields of a .msg text, in order of use.

    Skips comments, constants (``int8 FOO=1``) and primitive types; strips string bounds
    and array suffixes (``string<=5``, ``float64[3]``, ``Pose[<=4]``).
    """
    deps = []
    for raw in text.splitlines():
        fields = raw.split('#', 1)[0].split()
        if len(fields) < 2 or '=' in fields[1]:
            continue
        base = _SUFFIX.sub('', fields[0])
        if base in PRIMITIVES:
            continue
        if base == 'Header':
            base = 'std_msgs/Header'
        full = base.replace('/', '/msg/') if '/' in base else f'{pkg}/msg/{base}'
        if full not in deps:
            deps.append(full)
    return deps


def definition(type_name):
    """The complete ros2msg definition text of ``pkg/msg/Type``."""
    seen = [type_name]
    texts = {}
    i = 0
    while i < len(seen):
        t = seen[i]
        texts[t] = msg_file(t).read_text()
        for dep in dependencies(texts[t], t.split('/')[0]):
            if dep not in seen:
                seen.append(dep)
        i += 1
    out = texts[type_name].rstrip('\n')
    for t in seen[1:]:
        out += f'\n{SEPARATOR}\nMSG: {t}\n' + texts[t].rstrip('\n')
    return out + '\n'
