"""Complete ROS 2 message definitions, exactly as rosbag2 Jazzy writes them in an MCAP schema.

rosbag2 (``rosbag2_cpp/.../local_message_definition_source.cpp``, Jazzy) builds the
``ros2msg`` schema of ``pkg/msg/Type`` like this, and so does ``definition``:

* the text is the root type's ``.msg`` file as it is on disk (its final newline included);
* the dependencies of a ``.msg`` text are the field types matched by the regular expression
  ``MSG_FIELD_TYPE`` below (a word at the start of a line followed by an optional array
  suffix and white space) that are not in ``PRIMITIVES``; a type without ``/`` is in the
  package of the text that uses it (``Pose`` in geometry_msgs is ``geometry_msgs/Pose``),
  one with ``/`` is kept as the field writes it (``std_msgs/Header``);
* the dependencies of one text are visited in sorted order (a ``std::set``), depth-first:
  the first time a name is seen its block is appended, then its own dependencies, before
  the next sibling. A block is ``"\\n"``, a line of 80 ``=``, ``"MSG: " + name`` as
  written in the field (``MSG: std_msgs/Header``, not ``std_msgs/msg/Header``), a newline,
  and that type's ``.msg`` text. Because a ``.msg`` file ends with a newline, a blank line
  precedes every separator.

Where rosbag2 would find no ``.msg`` file for a type of the tree (it then falls back to
``ros2idl``, e.g. for ``wstring``), ``definition`` raises ``DefinitionNotFound``. The files
are looked up in ``<prefix>/share/<pkg>/msg/`` for every prefix of ``AMENT_PREFIX_PATH`` and
for ``sys.prefix`` (where the PyPI wheels install them); a type in ``BUNDLED`` that none of
them has (``tf2_msgs``, which has no wheel) is read from its text there, a copy of the file
of its Jazzy package.
"""
import json
import os
import re
import sys
from pathlib import Path

SEPARATOR = '=' * 80
#: rosbag2's PRIMITIVE_TYPES (Jazzy): note ``wstring`` is not in it
PRIMITIVES = frozenset({'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16',
                        'uint16', 'int32', 'uint32', 'int64', 'uint64', 'string'})
#: rosbag2's MSG_FIELD_TYPE_REGEX (std::regex ECMAScript; the same in Python's re)
MSG_FIELD_TYPE = re.compile(r'(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+')
#: rosbag2's PACKAGE_TYPENAME_REGEX for the names it looks up (``pkg/Type``, ``pkg/msg/Type``)
PACKAGE_TYPENAME = re.compile(r'^([a-zA-Z0-9_]+)/(?:msg/|srv/)?([a-zA-Z0-9_]+)$')
#: .msg texts of types without a wheel, byte for byte their Jazzy files (ros2/geometry2, jazzy)
BUNDLED = {'tf2_msgs/TFMessage': 'geometry_msgs/TransformStamped[] transforms\n'}
#: RIHS01 hashes of ``BUNDLED``'s types, as rosidl computes them (a Jazzy install's .json)
BUNDLED_HASH = {'tf2_msgs/msg/TFMessage':
                'RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087'}
MAX_DEPTH = 50     # rosbag2's ROSBAG2_CPP_LOCAL_MESSAGE_DEFINITION_SOURCE_MAX_RECURSION_DEPTH


class DefinitionNotFound(LookupError):
    """No .msg file for a type; the message names where it looked."""


def prefixes():
    """Install prefixes to search, in order."""
    ament = os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep)
    return [Path(p) for p in ament if p] + [Path(sys.prefix)]



def msg_file(type_name):
    """Path of the .msg file of ``pkg/msg/Type`` (or ``pkg/Type``, as a field writes it)."""
    m = PACKAGE_TYPENAME.match(type_name)
    if m is None:
        raise DefinitionNotFound(f'{type_name!r} is not a message type name (pkg/msg/Type)')
    pkg, name = m.groups()
    looked = [p / 'share' / pkg / 'msg' / f'{name}.msg' for p in prefixes()]
    for path in looked:
        if path.is_file():
            return path
    raise DefinitionNotFound(f'no message definition for {type_name}; looked in: '
                             + ', '.join(str(p) for p in looked))


def msg_text(type_name):
    """The .msg file's text exactly as on disk (no newline translation), else ``BUNDLED``'s."""
    try:
        return msg_file(type_name).read_bytes().decode()
    except DefinitionNotFound:
        m = PACKAGE_TYPENAME.match(type_name)
        text = m and BUNDLED.get('/'.join(m.groups()))
        if not text:
            raise
        return text


def type_hash(type_name):
    """The RIHS01 hash of ``pkg/msg/Type`` from the .json rosidl installs beside its .msg, else
    ``BUNDLED_HASH``'s, else "" (what rosbag2 writes for a type without one)."""
    pkg, _, name = type_name.split('/')
    for p in prefixes():
        path = p / 'share' / pkg / 'msg' / f'{name}.json'
        if path.is_file():
            return json.loads(path.read_text())['type_hashes'][0]['hash_string']
    return BUNDLED_HASH.get(type_name, '')


def dependencies(text, pkg):
    """The dependency names of a .msg text by rosbag2's rule, sorted (module docstring): as the
    fields write them, ``pkg/`` prefixed to one without a package."""
    names = {m.group(1) for m in MSG_FIELD_TYPE.finditer(text)} - PRIMITIVES
    return sorted({n if '/' in n else f'{pkg}/{n}' for n in names})


def definition(type_name):
    """The complete ros2msg definition text of ``pkg/msg/Type``, byte for byte rosbag2's."""
    if type_name.count('/') != 2 or type_name.split('/')[1] != 'msg':
        raise DefinitionNotFound(f'{type_name!r} is not a message type name (pkg/msg/Type)')
    seen = set()

    def append(name, depth):
        if depth <= 0:
            raise DefinitionNotFound(f'reached the maximum depth resolving {type_name}')
        try:
            text = msg_text(name)
        except DefinitionNotFound as exc:
            if name == type_name:
                raise
            raise DefinitionNotFound(
                f'{type_name} uses {name}, which has no .msg definition (rosbag2 would write '
                f'this type as ros2idl, which is not supported here): {exc}') from exc
        out = text
        for dep in dependencies(text, PACKAGE_TYPENAME.match(name).group(1)):
            if dep not in seen:
                seen.add(dep)
                out += f'\n{SEPARATOR}\nMSG: {dep}\n' + append(dep, depth - 1)
        return out
    return append(type_name, MAX_DEPTH)


def blocks(text):
    """[(name, body)] of a complete definition: ('', root text) first, then each MSG block
    (``body``: the type's .msg text); the inverse of ``definition``, for the tests."""
    parts = text.split(f'\n{SEPARATOR}\n')
    out = [('', parts[0])]
    for part in parts[1:]:
        head, _, body = part.partition('\n')
        if not head.startswith('MSG: '):
            raise ValueError(f'a block does not start with "MSG: ": {head!r}')
        out.append((head[5:], body))
    return out
