"""The documentation's promises: every public name of trajrep has an entry on the API pages,
and every Python example of README.md and docs/ runs.

Examples are the fenced ```python blocks of a page, run in order in one namespace per page
(in a temporary working directory, with matplotlib's Agg backend). A block preceded by the
line ``<!-- skip -->`` is not run; shell commands are ```bash or ```console blocks, output
and listings ```text."""

import ast
import importlib
import pathlib
import pkgutil
import re

import matplotlib
import pytest

import trajrep

ROOT = pathlib.Path(__file__).resolve().parents[1]
API_PAGES = sorted((ROOT / "docs" / "api").glob("*.md"))
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("**/*.md"))]
# trajrep's public modules (trajrep.paper, trajrep.plot, ...): those not named with an underscore.
PUBLIC_MODULES = sorted(
    f"trajrep.{module.name}"
    for module in pkgutil.iter_modules(trajrep.__path__)
    if not module.name.startswith("_")
)
# A fence: its indentation, its language (the info string's first word), its body, its end.
FENCE = re.compile(
    r"^(?P<indent>[ \t]*)```(?P<lang>[^\s`]*)[^\n]*\n(?P<body>.*?)^(?P=indent)```[ \t]*$",
    re.MULTILINE | re.DOTALL,
)
LANGUAGES = {"python", "bash", "console", "text", "toml", "yaml", "json"}
SKIP = "<!-- skip -->"


def fences(page: pathlib.Path):
    """``(language, first line number, body, skipped)`` of each fenced block of a page."""
    text = page.read_text(encoding="utf-8")
    for match in FENCE.finditer(text):
        indent = len(match["indent"])
        body = "".join(line[indent:] for line in match["body"].splitlines(keepends=True))
        before = text[: match.start()].rstrip().rsplit("\n", 1)[-1].strip()
        line = text.count("\n", 0, match.start()) + 2
        yield match["lang"], line, body, before == SKIP


def api_directives() -> set[str]:
    names = set()
    for page in API_PAGES:
        names.update(re.findall(r"^::: ([\w.]+)", page.read_text(encoding="utf-8"), re.MULTILINE))
    return names


def reexports(module) -> list[str]:
    """A module's public names: its ``__all__``, or else its explicit re-exports
    (``from ._x import Name as Name``, ``from . import sub as sub``) and its own public
    definitions."""
    if hasattr(module, "__all__"):
        return list(module.__all__)
    tree = ast.parse(pathlib.Path(module.__file__).read_text(encoding="utf-8"))
    names = []
    for node in tree.body:
        if isinstance(node, ast.ImportFrom):
            names += [a.asname for a in node.names if a.asname and a.asname == a.name]
        elif isinstance(node, ast.ClassDef | ast.FunctionDef) and not node.name.startswith("_"):
            names.append(node.name)
    return names


def test_every_public_name_has_an_api_entry():
    directives = api_directives()
    missing = [
        f"trajrep.{name}" for name in reexports(trajrep) if f"trajrep.{name}" not in directives
    ]
    assert not missing, f"no ::: entry on docs/api/*.md for {missing}"


@pytest.mark.parametrize("module_name", PUBLIC_MODULES)
def test_every_public_module_has_an_api_page(module_name):
    """A public module has its own ``:::`` entry, and each of its public names is documented
    there: by an entry of its own, or as a member of the module's entry, which renders the
    members that have a docstring."""
    griffe = pytest.importorskip("griffe")
    directives = api_directives()
    assert module_name in directives, f"no ::: {module_name} on docs/api/*.md"
    module = importlib.import_module(module_name)
    package = griffe.load("trajrep", search_paths=[str(ROOT)])
    undocumented = []
    for name in reexports(module):
        if f"{module_name}.{name}" in directives:
            continue
        obj = package[f"{module_name}.{name}".removeprefix("trajrep.")]
        if obj.docstring is None or not obj.docstring.value.strip():
            undocumented.append(name)
    assert not undocumented, f"{module_name}: no docstring, so no API entry, for {undocumented}"


def test_every_fence_names_its_language():
    bad = [
        f"{page.relative_to(ROOT)}:{line}: ```{lang}"
        for page in PAGES
        for lang, line, _, _ in fences(page)
        if lang not in LANGUAGES
    ]
    assert not bad, f"fenced blocks need one of {sorted(LANGUAGES)}: {bad}"


def pages_with_examples():
    return [
        pytest.param(page, id=str(page.relative_to(ROOT)))
        for page in PAGES
        if any(lang == "python" and not skip for lang, _, _, skip in fences(page))
    ]


@pytest.mark.parametrize("page", pages_with_examples())
def test_examples_run(page, tmp_path, monkeypatch):
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    monkeypatch.chdir(tmp_path)  # examples may write files (figures, solutions)
    namespace = {"__name__": "__main__"}
    try:
        for lang, line, body, skip in fences(page):
            if lang == "python" and not skip:
                # Padded so that a traceback names the line of the page.
                code = compile("\n" * (line - 1) + body, str(page), "exec")
                exec(code, namespace)
    finally:
        plt.close("all")
