"""Griffe extension for the API reference: a Google-style ``Example:`` section is parsed as an
``Examples:`` section, so its ``>>>`` lines render as Python code rather than as the nested block
quotes that Markdown makes of ``>`` (griffe reads only the plural as an examples section)."""

from __future__ import annotations

import re

import griffe

_SINGULAR = re.compile(r"^(\s*)Example:\s*$", flags=re.M)


class ExampleSections(griffe.Extension):
    def on_object(self, *, obj: griffe.Object, **kwargs) -> None:
        if obj.docstring is not None:
            obj.docstring.value = _SINGULAR.sub(r"\1Examples:", obj.docstring.value)
