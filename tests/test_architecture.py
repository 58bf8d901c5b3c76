"""The layers, enforced by a tool: import-linter's contracts (``pyproject.toml``) hold; imports inside product
functions do not grow beyond today's (each new one needs its ``# lazy:`` reason); ``docs/architecture.md`` names
only rooms that exist."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

from _infra import console_script

REPO = Path(__file__).resolve().parents[1]
PRODUCT = ("service", "reference_cache")
# Imports inside product functions without a "# lazy: <reason>" on their line, counted on 2026-12-22 (69 of 70
# without one). The count may only go down: hoist an import, or give a lazy one its reason.
UNREASONED_INNER_IMPORTS = 69


def test_import_contracts_hold() -> None:
    exe = console_script("lint-imports")
    r = subprocess.run([exe, "--no-cache"], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-6000:] + r.stderr[-2000:]
    assert "Contracts: 4 kept, 0 broken." in r.stdout, r.stdout[-3000:]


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


def test_architecture_doc_names_rooms_that_exist() -> None:
    doc = (REPO / "docs" / "architecture.md").read_text()
    table = doc[doc.index("| room | path | may import |") : doc.index("Contracts (")]
    rooms = re.findall(r"^\| [^|]+ \| `([^`]+)` \|", table, re.M)
    assert len(rooms) >= 10, rooms
    missing = [r for r in rooms if not (REPO / r).exists()]
    assert not missing, f"docs/architecture.md names rooms that do not exist: {missing}"
    # and the contracts it describes are the ones pyproject.toml declares
    pyproject = (REPO / "pyproject.toml").read_text()
    for name in ("layers", "the product never imports the evaluation package", "acyclic_siblings"):
        assert name in pyproject, name


def test_marloc_bench_reaches_the_evaluation_package_as_a_plugin() -> None:
    """``marloc bench`` is registered by entry point; the product's own modules do not name evaluation."""
    r = subprocess.run([sys.executable, "-m", "service.cli", "bench", "--help"], capture_output=True, text=True,
                       timeout=120, cwd=REPO)
    assert r.returncode == 0 and "scene_dir" in r.stdout, r.stdout + r.stderr
    for root in PRODUCT:
        for path in (REPO / root).rglob("*.py"):
            assert not re.search(r"^\s*(from|import) evaluation\b", path.read_text(), re.M), path
