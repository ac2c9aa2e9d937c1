"""A griffe extension for the API pages: trajrep's docstrings cross-reference in Sphinx roles
(:class:`Problem`, :func:`~trajrep.solve`, ...), which Markdown would print as they stand.

Each role becomes inline code, linked to its API entry when that entry is on one of the API
pages: an object named in a ``:::`` directive of ``docs/api/*.md``, or a public member of a
module named there. A reference to a member (``Problem.check``) links to the entry of its
object; anything else (``matplotlib.figure.Figure``, a private helper) stays plain code.
A reStructuredText table is shown as the text it is.
"""

from __future__ import annotations

import functools
import importlib
import pathlib
import re

import griffe

API_DIR = pathlib.Path(__file__).parent / "api"
ROLE = re.compile(r":(?:class|func|meth|attr|data|mod|obj|exc):`(~?)([\w.]+)`")
DIRECTIVE = re.compile(r"^::: ([\w.]+)", re.MULTILINE)
# A reStructuredText simple table: a border of "=" runs, a header, a border, rows, a border.
RST_TABLE = re.compile(r"^(=+(?: +=+)+)\n(?:.*\n)*?\1\n(?:.*\n)*?\1$", re.MULTILINE)


@functools.cache
def targets() -> frozenset[str]:
    """The identifiers that have an entry on the API pages."""
    roots = set()
    for page in API_DIR.glob("*.md"):
        roots.update(DIRECTIVE.findall(page.read_text(encoding="utf-8")))
    found = set(roots)
    for root in roots:
        try:
            module = importlib.import_module(root)
        except ImportError:
            continue  # an object, not a module
        names = getattr(module, "__all__", None)
        if names is None:
            names = [
                name
                for name, value in vars(module).items()
                if not name.startswith("_") and getattr(value, "__module__", None) == root
            ]
        found.update(f"{root}.{name}" for name in names)
    return frozenset(found)


def public_module(path: str) -> str:
    """The public module an object is documented under: ``trajrep._solve.solve`` ->
    ``trajrep``, ``trajrep.systems._unicycle.Unicycle`` -> ``trajrep.systems``."""
    parts = path.split(".")
    keep = []
    for part in parts[:-1]:
        if part.startswith("_"):
            break
        keep.append(part)
    return ".".join(keep) or parts[0]


def resolve(ref: str, context: str) -> str | None:
    """The API entry a reference written in the docstring of ``context`` points to."""
    known = targets()
    for candidate in (ref, f"{public_module(context)}.{ref}", f"trajrep.{ref}"):
        parts = candidate.split(".")
        for end in range(len(parts), 0, -1):
            prefix = ".".join(parts[:end])
            if prefix in known:
                return prefix
    return None


class SphinxRoles(griffe.Extension):
    def on_object(self, *, obj: griffe.Object, **kwargs) -> None:
        docstring = obj.docstring
        if docstring is None:
            return
        # Shown as it is written, in a text block (Markdown would run its lines together).
        docstring.value = RST_TABLE.sub(lambda m: f"```text\n{m.group(0)}\n```", docstring.value)
        if ":`" not in docstring.value:
            return

        def replace(match: re.Match) -> str:
            tilde, ref = match.groups()
            text = ref.rsplit(".", 1)[-1] if tilde else ref
            target = resolve(ref, obj.path)
            return f"[`{text}`][{target}]" if target else f"`{text}`"

        docstring.value = ROLE.sub(replace, docstring.value)
