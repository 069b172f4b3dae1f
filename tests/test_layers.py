"""The layering rules import-linter cannot check (it sees only import statements).

``lint-imports`` (run by ``.ci/run``) checks the import arrows with the contracts in
``pyproject.toml``. This file reads those same contracts and adds, from the source's syntax tree:

* **string references**: a string that *is* a module reference (``"sim_hardware.stage:build"``,
  ``importlib.import_module("models.fit")``) to a package the layer may not import; and
  ``drivers`` never names ``sim_hardware`` at all, not even inside a sentence;
* **private names**: ``from x import _name`` or ``module._name`` of another module (a package's
  own ``_private`` *modules* are import-linter's ``private-modules`` contract);
* **external packages**: ``core`` imports only the standard library and numpy, ``models`` only
  those, scipy, numba and ``core``;
* **completeness**: every module of ``drivers`` is either an interface module or forbidden to
  ``protocols`` in the contract, so a new back-end cannot slip past it.

``KNOWN_*`` list the back-arrows other branches are removing: each is deleted when its fix lands
(the test fails on an entry that no longer occurs, as import-linter does for ``ignore_imports``).
"""
from __future__ import annotations

import ast
import re
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CONTRACTS = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
PACKAGES: list[str] = CONTRACTS["root_packages"]

#: packages whose text never names another package, not even in prose (docs/architecture.md)
NEVER_NAMED = {"drivers": ("sim_hardware",)}
#: third-party packages each low layer may import (besides the standard library and itself)
EXTERNAL_ALLOWED = {"core": {"numpy"}, "models": {"numpy", "scipy", "numba", "core"},
                    "rundata": {"numpy", "core", "h5py"}}
#: modules of ``drivers`` that ``protocols`` may import: the device contracts
INTERFACE_MODULES = {"drivers", "drivers.interfaces", "drivers.errors", "drivers.clock",
                     "drivers.rig", "drivers.limits"}

# KNOWN BACK-ARROWS (module, what it names), removed by the branch in the comment.
KNOWN_STRING_REFERENCES: set[tuple[str, str]] = set()   # none left (rig composition: rigs/)
KNOWN_PRIVATE_NAMES: set[tuple[str, str]] = set()   # none left


@dataclass(frozen=True)
class Violation:
    """One wrong arrow: ``module`` (dotted) at ``line`` names ``target``; ``why`` is the rule."""

    module: str
    line: int
    target: str
    why: str

    def __str__(self) -> str:
        path = ROOT / (self.module.replace(".", "/") + ".py")
        if not path.exists():
            path = path.with_suffix("") / "__init__.py"
        return f"{path.relative_to(ROOT)}:{self.line}: {self.target!r} — {self.why}"


# ------------------------------------------------------------------------ the project's modules
def project_modules() -> dict[str, Path]:
    """Dotted name → file of every module of the root packages."""
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


MODULES = project_modules()


def _is_module(name: str) -> bool:
    return name in MODULES


def _within(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def forbidden_for(package: str) -> set[str]:
    """Modules ``package`` may neither import nor name, from the pyproject contracts."""
    out: set[str] = set()
    for contract in CONTRACTS["contracts"]:
        if contract["type"] == "layers":
            layers = [[p.strip() for p in re.split(r"[|:]", layer)]
                      for layer in contract["layers"]]
            for i, layer in enumerate(layers):
                if package in layer:
                    out.update(p for higher in layers[:i] for p in higher)
                    out.update(p for p in layer if p != package)   # siblings are independent
        elif contract["type"] == "forbidden" and package in contract["source_modules"]:
            out.update(contract["forbidden_modules"])
    return out


# ------------------------------------------------------------------------ the checks
def _resolve(module: str, node: ast.ImportFrom, is_package: bool) -> str:
    """Absolute module of ``from X import ...`` inside ``module``."""
    if not node.level:
        return node.module or ""
    base = module.split(".")
    if not is_package:
        base = base[:-1]
    base = base[:len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


_MODULE_REF = re.compile(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)*(:[A-Za-z_]\w*)?")


def string_references(module: str, source: str) -> list[Violation]:
    """Strings in ``source`` (module ``module``) that name a module its layer may not use."""
    package = module.split(".")[0]
    forbidden = forbidden_for(package)
    never = NEVER_NAMED.get(package, ())
    out = []
    for node in ast.walk(ast.parse(source)):
        if not (isinstance(node, ast.Constant) and isinstance(node.value, str)):
            continue
        text = node.value.strip()
        ref = text.split(":")[0]
        if _MODULE_REF.fullmatch(text) and any(_within(ref, f) for f in forbidden):
            out.append(Violation(module, node.lineno, text,
                                 f"a reference to a module {package} may not use"))
            continue
        for word in never:
            for hit in re.finditer(rf"\b{word}\b(?:[./:]\w+)*", node.value):
                out.append(Violation(module, node.lineno, hit.group(0),
                                     f"{package} never names {word}, not even in a string"))
    return out


def private_names(module: str, source: str, is_package: bool = False) -> list[Violation]:
    """``from x import _name`` / ``alias._name`` of another module's private (non-module) name."""
    out = []
    tree = ast.parse(source)
    aliases: dict[str, str] = {}          # local name -> project module it is bound to
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] in PACKAGES:
                    aliases[a.asname or a.name.split(".")[0]] = (a.name if a.asname
                                                                 else a.name.split(".")[0])
        elif isinstance(node, ast.ImportFrom):
            source_module = _resolve(module, node, is_package)
            for a in node.names:
                full = f"{source_module}.{a.name}"
                if _is_module(full):
                    aliases[a.asname or a.name] = full
                elif _private(a.name) and source_module != module:
                    out.append(Violation(module, node.lineno, full,
                                         "imports another module's private name"))
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                and node.value.id in aliases and _private(node.attr)):
            full = f"{aliases[node.value.id]}.{node.attr}"
            if not _is_module(full) and aliases[node.value.id] != module:
                out.append(Violation(module, node.lineno, full,
                                     "uses another module's private name"))
    return out


def external_imports(module: str, source: str) -> list[Violation]:
    """Imports of third-party packages a low layer (``core``, ``models``) may not use."""
    package = module.split(".")[0]
    if package not in EXTERNAL_ALLOWED:
        return []
    allowed = EXTERNAL_ALLOWED[package] | set(sys.stdlib_module_names) | {package}
    out = []
    for node in ast.walk(ast.parse(source)):
        names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                 else [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level
                 else [])
        for name in names:
            if name.split(".")[0] not in allowed:
                out.append(Violation(module, node.lineno, name,
                                     f"{package} imports only the standard library and "
                                     f"{', '.join(sorted(EXTERNAL_ALLOWED[package]))}"))
    return out


def _all(check) -> list[Violation]:
    out = []
    for name, path in MODULES.items():
        text = path.read_text(encoding="utf-8")
        if check is private_names:
            out += check(name, text, path.name == "__init__.py")
        else:
            out += check(name, text)
    return out


def _report(found: list[Violation], known: set[tuple[str, str]]) -> str:
    """'' when ``found`` is exactly the listed known arrows, else what is wrong, one per line."""
    keys = {(v.module, v.target) for v in found}
    new = [str(v) for v in found if (v.module, v.target) not in known]
    stale = [f"{m}: {t!r} — listed as a known back-arrow but gone: delete it from the list"
             for m, t in sorted(known - keys)]
    return "\n".join(new + stale)


# ------------------------------------------------------------------------ the tests
def test_no_string_references_to_modules_a_layer_may_not_use():
    text_files = [p for p in (ROOT / "drivers").rglob("*") if p.suffix in {".toml", ".md"}]
    found = _all(string_references)
    for path in text_files:                         # drivers' data files never name it either
        for i, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            if re.search(r"\bsim_hardware\b", line):
                found.append(Violation(str(path.relative_to(ROOT)), i, line.strip(),
                                       "drivers never names sim_hardware"))
    problems = _report(found, KNOWN_STRING_REFERENCES)
    assert not problems, "string references against the layers:\n" + problems


def test_no_module_uses_another_modules_private_names():
    problems = _report(_all(private_names), KNOWN_PRIVATE_NAMES)
    assert not problems, "private names used across modules:\n" + problems


def test_core_and_models_import_only_their_allowed_packages():
    problems = _report(_all(external_imports), set())
    assert not problems, "imports of packages the low layers may not use:\n" + problems


def test_every_drivers_module_is_an_interface_or_forbidden_to_protocols():
    forbidden = forbidden_for("protocols")
    loose = [m for m in MODULES if _within(m, "drivers") and m not in INTERFACE_MODULES
             and not any(_within(m, f) for f in forbidden)]
    assert not loose, (f"{loose}: neither an interface module (INTERFACE_MODULES here) nor in "
                       "the protocols-interfaces-only contract of pyproject.toml: add it to one")


# ------------------------------------------------------------------------ the checker itself
@pytest.mark.parametrize("module,source,expected", [
    ("drivers.x", 'B = {"s": "sim_hardware.stage:build"}', ["sim_hardware.stage:build"]),
    ("drivers.x", '"""Built by sim_hardware/rigs."""', ["sim_hardware/rigs"]),
    ("drivers.x", 'import importlib\nimportlib.import_module("sim_hardware.stage")',
     ["sim_hardware.stage"]),
    ("protocols.x", 'M = "models.fit:fit_models"', ["models.fit:fit_models"]),
    ("protocols.x", 'M = "drivers.pi_c863"', ["drivers.pi_c863"]),
    ("protocols.x", '"""The models layer is not used here."""', []),   # prose, not a reference
    ("protocols.x", 'M = "drivers.interfaces"', []),
    ("models.x", 'M = "app.cli"', ["app.cli"]),
    ("sim_hardware.x", 'M = "drivers.pi_c863"', []),                    # downwards is fine
])
def test_string_check_flags_references_and_only_those(module, source, expected):
    assert [v.target for v in string_references(module, source)] == expected


@pytest.mark.parametrize("module,source,expected", [
    ("app.x", "from models.fit import _jsonable, fit_models", ["models.fit._jsonable"]),
    ("models.x", "from .sdves import _initial_capacity", ["models.sdves._initial_capacity"]),
    ("models.x", "from . import _sdves_kernel as k\nk.run_force(1)", []),   # a private module
    ("models.x", "from . import sdves\nsdves._initial_capacity(3)",
     ["models.sdves._initial_capacity"]),
    ("app.x", "import models.fit as f\nf._jsonable(1)", ["models.fit._jsonable"]),
    ("app.x", "import numpy as np\nnp._NoValue", []),                      # not the project's
    ("app.x", "from models import __all__", []),
])
def test_private_name_check(module, source, expected):
    assert [v.target for v in private_names(module, source)] == expected


def test_external_import_check():
    src = "import math\nimport numpy as np\nfrom scipy import special\nimport matplotlib\n"
    assert [v.target for v in external_imports("models.x", src)] == ["matplotlib"]
    assert [v.target for v in external_imports("core.x", src)] == ["scipy", "matplotlib"]
    assert external_imports("app.x", src) == []


def test_forbidden_sets_follow_the_contracts():
    assert forbidden_for("drivers") >= {"sim_hardware", "protocols", "app"}
    assert "models" not in forbidden_for("drivers")
    assert forbidden_for("protocols") >= {"app", "rigs", "models", "sim_hardware",
                                          "drivers.backends", "drivers.pi_c863"}
    assert forbidden_for("rigs") >= {"app", "protocols"}
    assert forbidden_for("core") >= {"models", "drivers", "app"}
    assert forbidden_for("app") == set()
