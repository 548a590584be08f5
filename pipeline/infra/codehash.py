"""A hash of the code a stage runs: each project module it imports, transitively, as its syntax
tree without comments and docstrings, so that editing a docstring reruns nothing."""

from __future__ import annotations

import ast
import hashlib
from functools import cache
from pathlib import Path

__all__ = ["NOT_CODE", "PACKAGES", "ROOT", "code_hashes"]

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("aircraft", "ccwnet", "fieldrules", "pipeline")
"""The project's packages: their modules are hashed, every other import is a library."""
NOT_CODE = frozenset(
    {"pipeline.config", "pipeline.profiles", "pipeline.overrides", "pipeline.infra.provenance"}
)
"""Modules whose hash is left out of the code hashes: the profiles' values are the stamps'
settings already (editing one stage's settings must not rerun every stage), the override parser
only reads them, and provenance only records how outputs were made."""


def _module_file(module: str) -> Path | None:
    base = ROOT.joinpath(*module.split("."))
    for path in (base.with_suffix(".py"), base / "__init__.py"):
        if path.is_file():
            return path
    return None


def _is_package(module: str) -> bool:
    path = _module_file(module)
    return path is not None and path.name == "__init__.py"


def _absolute(module: str, node: ast.ImportFrom) -> str:
    """The module an `ImportFrom` in `module` reads, relative imports resolved."""
    base = node.module or ""
    if not node.level:
        return base
    package = module if _is_package(module) else module.rpartition(".")[0]
    parts = package.split(".")[: len(package.split(".")) - node.level + 1]
    return ".".join([*parts, base]) if base else ".".join(parts)


def _version(module: str) -> tuple[str, str, int, int]:
    """The module with its file as it is now (path, modification time, size): what the parses
    below are cached by, so that an edited file is read again."""
    path = _module_file(module)
    status = path.stat()
    return module, str(path), status.st_mtime_ns, status.st_size


def _reexports(package: str) -> dict[str, str] | None:
    """For a package whose __init__ only gathers names (imports, `__all__`, docs), the module
    that defines each name it exports; None for a package with code of its own."""
    return _reexports_of(*_version(package))


@cache
def _reexports_of(package: str, path: str, _mtime: int, _size: int) -> dict[str, str] | None:
    tree = ast.parse(Path(path).read_text(), filename=package)
    found: dict[str, str] = {}
    for node in tree.body:
        if isinstance(node, ast.ImportFrom):
            source = _absolute(package, node)
            for alias in node.names:
                found[alias.asname or alias.name] = _defining(source, alias.name)
        elif (lazy := _lazy_names(node)) is not None:
            found.update({name: _defining(module, name) for name, module in lazy.items()})
        elif not (
            isinstance(node, ast.Import)
            or _is_all(node)
            or _is_docstring(node)
            or _is_type_checking(node)
            or _is_lazy_hook(node)
        ):
            return None
    return found


def _lazy_names(node: ast.stmt) -> dict[str, str] | None:
    """A lazily gathering __init__'s `_WHERE = {"Name": "package.module", ...}`: each name and
    the module it is imported from when first asked for (ccwnet/__init__.py)."""
    if not (
        isinstance(node, ast.Assign) and [getattr(t, "id", "") for t in node.targets] == ["_WHERE"]
    ):
        return None
    if not isinstance(node.value, ast.Dict):
        return None
    pairs = list(zip(node.value.keys, node.value.values, strict=True))
    if not all(isinstance(k, ast.Constant) and isinstance(v, ast.Constant) for k, v in pairs):
        return None
    return {k.value: v.value for k, v in pairs}


def _is_type_checking(node: ast.stmt) -> bool:
    return isinstance(node, ast.If) and getattr(node.test, "id", "") == "TYPE_CHECKING"


def _is_lazy_hook(node: ast.stmt) -> bool:
    """The module-level `__getattr__` and `__dir__` that import _WHERE's names on first use."""
    return isinstance(node, ast.FunctionDef) and node.name in ("__getattr__", "__dir__")


def _is_all(node: ast.stmt) -> bool:
    return isinstance(node, ast.Assign) and [getattr(t, "id", "") for t in node.targets] == [
        "__all__"
    ]


def _is_docstring(node: ast.stmt) -> bool:
    return isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant)


def _defining(module: str, name: str) -> str:
    """The project module whose code `from module import name` runs for `name`."""
    if _module_file(f"{module}.{name}") is not None:
        return f"{module}.{name}"
    if module.split(".")[0] in PACKAGES and _is_package(module):
        names = _reexports(module)
        if names is not None and name in names:
            return names[name]
    return module


def _imports(module: str, tree: ast.Module) -> set[str]:
    """The project modules `module` imports (at any depth of its code), with their packages.

    A package whose __init__ only gathers names is no dependency of its own: importing a name
    through it depends on the module that defines the name, so that editing one part of a
    library does not rerun the stages that use another part of it."""
    found: set[str] = set()
    for node in ast.walk(tree):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = _absolute(module, node)
            names = (
                [_defining(base, a.name) for a in node.names]
                if node.names[0].name != "*"
                else [base]
            )
        for name in names:
            parts = name.split(".")
            if parts[0] not in PACKAGES:
                continue
            for k in range(1, len(parts) + 1):  # a package's __init__ runs on import too
                prefix = ".".join(parts[:k])
                if _module_file(prefix) is None:
                    continue
                if k < len(parts) and _is_package(prefix) and _reexports(prefix) is not None:
                    continue  # it only gathers names: its imports run, its code is none
                found.add(prefix)
    return found - {module}


def _strip_docstrings(tree: ast.Module) -> ast.Module:
    """The tree without its bare string statements: docs are not code."""
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(body, list):
            kept = [
                s
                for s in body
                if not (
                    isinstance(s, ast.Expr)
                    and isinstance(s.value, ast.Constant)
                    and isinstance(s.value.value, str)
                )
            ]
            node.body = kept or [ast.Pass()]
    return tree


@cache
def _analysed(module: str, path: str, _mtime: int, _size: int) -> tuple[frozenset[str], str]:
    """The project modules a module imports, and the SHA-256 of its code."""
    tree = ast.parse(Path(path).read_text(), filename=module)
    imports = frozenset(_imports(module, tree))
    return imports, hashlib.sha256(ast.dump(_strip_docstrings(tree)).encode()).hexdigest()


@cache
def code_hashes(module: str) -> dict[str, str]:
    """SHA-256 of the code (comments and docstrings aside) of `module` and of every project
    module it imports, transitively, by module name."""
    hashes: dict[str, str] = {}
    todo = [module]
    while todo:
        name = todo.pop()
        if name in hashes:
            continue
        imports, hashes[name] = _analysed(*_version(name))
        if name not in NOT_CODE:  # a stage that runs a settings class's code imports it itself
            todo += sorted(imports)
    return {k: v for k, v in sorted(hashes.items()) if k not in NOT_CODE}
