"""The folders' dependency order: robots <- safety <- runtime <- policies <- tools, no import back up.

Read from the source (ast), so a lazy import inside a function, or one by ``importlib.import_module``,
counts as much as one at the top.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ORDER = ("robots", "safety", "runtime", "policies", "tools")


def _tether_imports(path: Path) -> set[str]:
    """The tether packages (``robots``, ``safety``, ...) a module imports, relative imports resolved."""
    package = path.relative_to(ROOT).parts[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif (isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", None))
              in ("import_module", "__import__") and node.args and isinstance(node.args[0], ast.Constant)):
            names = [str(node.args[0].value)]  # importlib.import_module("tether.x"): an import all the same
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: within its own package (policies/agents -> policies)
                found.add(package)
                continue
            names = [node.module or ""]
        else:
            continue
        for name in names:
            parts = name.split(".")
            if parts[0] == "tether" and len(parts) > 1:
                found.add(parts[1])
    return found


@pytest.mark.parametrize("package", ORDER)
def test_no_package_imports_one_above_it(package: str) -> None:
    allowed = set(ORDER[: ORDER.index(package) + 1])
    bad = {str(p.relative_to(ROOT)): sorted(_tether_imports(p) - allowed)
           for p in sorted((ROOT / package).rglob("*.py"))}
    assert not {p: b for p, b in bad.items() if b}, f"{package} may import only {sorted(allowed)}"


def test_every_policy_lives_under_policies() -> None:
    """The runtime holds the policy interface only: no controller, no spec parser, no artifact loader."""
    from tether.policies import builtin
    from tether.runtime import policy

    assert {"ZeroPolicy", "PDPolicy", "SinePolicy", "RandomPolicy", "make_policy"} <= set(vars(builtin))
    assert {n for n, v in vars(policy).items() if isinstance(v, type) and v.__module__ == policy.__name__} == {
        "Observation", "Policy"}
    assert not (ROOT / "runtime" / "policies.py").exists()
