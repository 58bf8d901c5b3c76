"""The layers, enforced by a tool: import-linter's contracts (``pyproject.toml``) hold; every import inside a
product function says why it is lazy (``# lazy: <reason>``); no product module over 600 lines and no function over
80 unless listed below with its reason (a ratchet: an entry that no longer needs to be listed fails, so the list
only shrinks); ``docs/architecture.md`` names only rooms that exist."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

from _infra import console_script

REPO = Path(__file__).resolve().parents[1]
PRODUCT = ("service", "reference_cache")
# Imports inside product functions without a "# lazy: <reason>" on their first line (69 on 2026-12-22 morning;
# each hoisted or given its reason since). Keep it at 0: hoist an import, or say why it must be lazy.
UNREASONED_INNER_IMPORTS = 0

MAX_MODULE_LINES = 600
MAX_FUNCTION_LINES = 80
_LOCALIZATION = "a localization stage not yet split by concern (docs/architecture.md, \"What is left\")"
# What may exceed the size rule, and why (docs/architecture.md, "What is left"). Only remove entries.
OVERSIZED: dict[str, str] = {
}


def test_import_contracts_hold() -> None:
    exe = console_script("lint-imports")
    r = subprocess.run([exe, "--no-cache"], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-6000:] + r.stderr[-2000:]
    assert "Contracts: 6 kept, 0 broken." in r.stdout, r.stdout[-3000:]


def _inner_imports() -> list[tuple[str, int, str]]:
    out = []
    for root in PRODUCT:
        for path in sorted((REPO / root).rglob("*.py")):
            src = path.read_text()
            lines = src.splitlines()
            for fn in ast.walk(ast.parse(src)):
                if isinstance(fn, ast.FunctionDef | ast.AsyncFunctionDef):
                    for node in ast.walk(fn):
                        if isinstance(node, ast.Import | ast.ImportFrom):
                            out.append((str(path.relative_to(REPO)), node.lineno, lines[node.lineno - 1].strip()))
    return sorted(set(out))


def test_imports_inside_functions_do_not_grow() -> None:
    unreasoned = [i for i in _inner_imports() if "# lazy:" not in i[2]]
    listing = "\n".join(f"{p}:{n}: {line}" for p, n, line in unreasoned)
    assert len(unreasoned) <= UNREASONED_INNER_IMPORTS, (
        f"{len(unreasoned)} imports inside product functions without a '# lazy: <reason>' "
        f"(at most {UNREASONED_INNER_IMPORTS}): import at the top, or say why it must be lazy\n{listing}"
    )


def _sizes() -> dict[str, int]:
    """``{path: lines}`` of every product module and ``{path::function: lines}`` of every function in one."""
    out: dict[str, int] = {}
    for root in PRODUCT:
        for path in sorted((REPO / root).rglob("*.py")):
            rel = str(path.relative_to(REPO))
            src = path.read_text()
            out[rel] = len(src.splitlines())
            for fn in ast.walk(ast.parse(src)):
                if isinstance(fn, ast.FunctionDef | ast.AsyncFunctionDef):
                    key = f"{rel}::{fn.name}"
                    out[key] = max(out.get(key, 0), fn.end_lineno - fn.lineno + 1)  # type: ignore[operator]
    return out


def _oversized(sizes: dict[str, int]) -> dict[str, int]:
    return {k: n for k, n in sizes.items() if n > (MAX_FUNCTION_LINES if "::" in k else MAX_MODULE_LINES)}


def test_modules_and_functions_keep_to_the_size_rule() -> None:
    over = _oversized(_sizes())
    unlisted = {k: n for k, n in over.items() if k not in OVERSIZED}
    assert not unlisted, (
        f"over {MAX_MODULE_LINES} lines a module / {MAX_FUNCTION_LINES} a function, and not in OVERSIZED: "
        f"{unlisted} (split it; only where it must stay whole, list it with its reason)"
    )
    stale = sorted(set(OVERSIZED) - set(over))
    assert not stale, f"within the size rule now: remove from OVERSIZED (the list only shrinks): {stale}"


def test_the_size_rule_sees_an_oversized_module_and_function() -> None:
    """The rule's own check: a long module and a long function are seen, a short one is not."""
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_FUNCTION_LINES))
    src = f"def long():\n{body}\n\n\ndef short():\n    return 1\n"
    tree = ast.parse(src)
    fns = {f.name: f.end_lineno - f.lineno + 1 for f in tree.body if isinstance(f, ast.FunctionDef)}
    sizes = {"m.py": MAX_MODULE_LINES + 1, **{f"m.py::{k}": n for k, n in fns.items()}}
    assert set(_oversized(sizes)) == {"m.py", "m.py::long"}


def test_architecture_doc_names_rooms_that_exist() -> None:
    doc = (REPO / "docs" / "architecture.md").read_text()
    table = doc[doc.index("| room | path | may import |") : doc.index("Contracts (")]
    rooms = re.findall(r"^\| [^|]+ \| `([^`]+)` \|", table, re.M)
    assert len(rooms) >= 10, rooms
    missing = [r for r in rooms if not (REPO / r).exists()]
    assert not missing, f"docs/architecture.md names rooms that do not exist: {missing}"
    # and the contracts it describes are the ones pyproject.toml declares
    pyproject = (REPO / "pyproject.toml").read_text()
    contracts = (
        "layers", "the product never imports the evaluation package", "acyclic_siblings", "localization stages",
    )
    for name in contracts:
        assert name in pyproject, name


def test_marloc_bench_reaches_the_evaluation_package_as_a_plugin() -> None:
    """``marloc bench`` is registered by entry point; the product's own modules do not name evaluation."""
    r = subprocess.run([sys.executable, "-m", "service.cli", "bench", "--help"], capture_output=True, text=True,
                       timeout=120, cwd=REPO)
    assert r.returncode == 0 and "scene_dir" in r.stdout, r.stdout + r.stderr
    for root in PRODUCT:
        for path in (REPO / root).rglob("*.py"):
            assert not re.search(r"^\s*(from|import) evaluation\b", path.read_text(), re.M), path
