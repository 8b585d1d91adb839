"""Reading what a user hands in (a config file, a ``--set`` value) within bounds, and echoing it in an
error message within bounds.

A config is small: the packaged ones are a few kilobytes, nest three levels and hold a few hundred
values. The bounds below are far beyond that and far below what exhausts a machine:

* a config file must be a regular file (not ``/dev/zero``, ``/dev/urandom`` or a FIFO, which would be
  read forever or block) of at most :data:`MAX_CONFIG_BYTES`;
* YAML may nest at most :data:`MAX_DEPTH` levels (deeper, PyYAML's recursive composer raised
  ``RecursionError``), hold scalars of at most :data:`MAX_SCALAR_CHARS` characters (a number of more
  digits than Python converts, 4300, was a ``ValueError`` traceback) and expand, aliases followed, to at
  most :data:`MAX_VALUES` values (a few hundred bytes of nested anchors expand to billions);
* numbers written with an exponent but no dot (``1e6``, which YAML 1.1 reads as a string) are read
  as floats, so that no config field needs to take a string for a number;
* an error message shows a value by :func:`shown`: at most about :data:`MAX_SHOWN_CHARS` characters,
  never building the full repr of a large or self-referencing value.
"""

from __future__ import annotations

import os
import re
import reprlib
import stat
from pathlib import Path
from typing import Any

import yaml

MAX_CONFIG_BYTES = 1 << 20
MAX_DEPTH = 32
MAX_SCALAR_CHARS = 4096
MAX_VALUES = 100_000
MAX_SHOWN_CHARS = 200


class InputLimitError(ValueError):
    """A config file or value beyond one of this module's bounds (the message says which)."""


class BoundedLoader(yaml.SafeLoader):
    """yaml.SafeLoader within the bounds of the module docstring."""

    def __init__(self, stream: Any) -> None:
        super().__init__(stream)
        self.depth = 0

    def compose_node(self, parent: Any, index: Any) -> Any:
        self.depth += 1
        if self.depth > MAX_DEPTH:
            raise InputLimitError(f"it nests deeper than {MAX_DEPTH} levels")
        try:
            node = super().compose_node(parent, index)
        finally:
            self.depth -= 1
        if isinstance(node, yaml.ScalarNode) and len(node.value) > MAX_SCALAR_CHARS:
            raise InputLimitError(f"a value of {len(node.value)} characters; at most {MAX_SCALAR_CHARS} are read")
        return node

    def get_single_data(self) -> Any:
        node = self.get_single_node()
        if node is None:
            return None
        if _expanded_size(node, {}) > MAX_VALUES:
            raise InputLimitError(f"it expands (aliases followed) to more than {MAX_VALUES} values")
        return self.construct_document(node)


BoundedLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float", re.compile(r"^[-+]?[0-9][0-9_]*(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"), list("-+0123456789"))


def _expanded_size(node: yaml.Node, sizes: dict[int, int]) -> int:
    """How many values ``node`` stands for with every alias expanded (each shared node counted once per
    use, computed once: linear in the document). Nesting is bounded by MAX_DEPTH, so is the recursion."""
    key = id(node)
    if key not in sizes:
        children = node.value if isinstance(node, yaml.SequenceNode) else (
            [item for pair in node.value for item in pair] if isinstance(node, yaml.MappingNode) else [])
        sizes[key] = 1 + sum(_expanded_size(child, sizes) for child in children)
    return sizes[key]


def parse_yaml(text: str) -> Any:
    """``yaml.safe_load`` within the bounds (InputLimitError); yaml.YAMLError for bad syntax."""
    return yaml.load(text, Loader=BoundedLoader)  # noqa: S506 - a SafeLoader


def read_config_text(path: Path) -> str:
    """The UTF-8 text of a config file: a regular file of at most MAX_CONFIG_BYTES (InputLimitError);
    OSError if it cannot be opened, UnicodeDecodeError if it is not UTF-8."""
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)  # a FIFO must not block the open
    with os.fdopen(fd, "rb") as f:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise InputLimitError("it is not a regular file (a device, FIFO or socket)")
        data = f.read(MAX_CONFIG_BYTES + 1)
    if len(data) > MAX_CONFIG_BYTES:
        raise InputLimitError(f"it is larger than {MAX_CONFIG_BYTES} bytes")
    return data.decode("utf-8")


_SHOWN = reprlib.Repr()
_SHOWN.maxlevel, _SHOWN.maxlist, _SHOWN.maxtuple, _SHOWN.maxdict = 3, 8, 8, 8
_SHOWN.maxstring, _SHOWN.maxother, _SHOWN.maxlong = MAX_SHOWN_CHARS, MAX_SHOWN_CHARS, 40


def shown(value: Any) -> str:
    """A repr of ``value`` for an error message, bounded (see the module docstring)."""
    if isinstance(value, int) and not isinstance(value, bool) and value.bit_length() > 1000:
        return f"an integer of about {int(value.bit_length() * 0.30103) + 1} digits"  # str() would refuse it
    text = _SHOWN.repr(value)
    return text if len(text) <= MAX_SHOWN_CHARS else text[:MAX_SHOWN_CHARS] + "..."
