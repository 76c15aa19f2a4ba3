"""Dependencies point downward, read from the source with `ast` (nothing is imported to check them).

The runtime package never reaches up into developer code (`keyregion.bench`) or the command
line (`keyregion.cli`); the simulator sits below the pipeline and the plots; the identity
dictionary is data, checked without loading the encoder (torch). Lazy imports inside functions
count too. Importing a module changes nothing global: `keyregion.mavlink` sets pymavlink's
environment only when a bridge opens.
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "keyregion"


def imported(path: Path, root: Path = PACKAGE.parent) -> set[str]:
    """Every module `path` (under `root`) imports, relative imports resolved; `from a import b`
    also yields `a.b`, as b may be a module."""
    parts = path.relative_to(root).with_suffix("").parts
    name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = ".".join(package.split(".")[:len(package.split(".")) - node.level + 1])
                source = f"{base}.{node.module}" if node.module else base
            else:
                source = node.module
            found |= {source} | {f"{source}.{alias.name}" for alias in node.names}
    return found


def _offending(paths: list[Path], banned: tuple[str, ...]) -> dict[str, list[str]]:
    hits = {}
    for path in paths:
        bad = sorted(m for m in imported(path) if any(m == b or m.startswith(b + ".") for b in banned))
        if bad:
            hits[str(path.relative_to(PACKAGE.parent))] = bad
    return hits


ALL = sorted(PACKAGE.rglob("*.py"))
RULES = {
    "runtime → bench": ([p for p in ALL if "bench" not in p.relative_to(PACKAGE).parts], ("keyregion.bench",)),
    "sim → plots, mapping, localization, cli": (
        sorted((PACKAGE / "sim").rglob("*.py")),
        ("keyregion.plots", "keyregion.mapping", "keyregion.localization", "keyregion.cli")),
    "dictionary → encoders, torch": ([PACKAGE / "dictionary.py"], ("keyregion.encoders", "torch")),
    "package → cli": (ALL, ("keyregion.cli", "cli")),
}


@pytest.mark.parametrize("rule", list(RULES))
def test_no_module_imports_upward(rule):
    paths, banned = RULES[rule]
    assert paths, f"{rule}: no files found under {PACKAGE}"
    assert _offending(paths, banned) == {}


def test_the_scanner_resolves_relative_lazy_and_package_imports(tmp_path):
    assert {"keyregion.sim.scene", "keyregion.camera", "numpy"} <= imported(PACKAGE / "sim" / "fly.py")
    probe = tmp_path / "keyregion" / "sim" / "probe.py"
    probe.parent.mkdir(parents=True)
    probe.write_text("def f():\n    from .. import plots\n    from ..cli import eval\n    from . import scene\n")
    assert {"keyregion.plots", "keyregion.cli.eval", "keyregion.sim.scene"} <= imported(probe, tmp_path)


def _fresh_python(code: str) -> subprocess.CompletedProcess:
    """`code` in a new interpreter whose environment has no MAVLink settings, as a user's would."""
    env = {k: v for k, v in os.environ.items() if k not in ("MAVLINK20", "MAVLINK_DIALECT")}
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)


def test_importing_mavlink_leaves_the_environment_alone():
    # OpenCV's own import sets LD_LIBRARY_PATH (its loader config), whoever imports it: imported first
    done = _fresh_python("import os, sys\nimport cv2\nbefore = dict(os.environ)\nimport keyregion.mavlink\n"
                         "changed = {k for k in set(before) | set(os.environ) if before.get(k) != os.environ.get(k)}\n"
                         "assert not changed, changed\nassert 'pymavlink.mavutil' not in sys.modules\n")
    assert done.returncode == 0, done.stderr


def test_the_dictionary_loads_without_torch():
    done = _fresh_python("import sys\nimport keyregion.dictionary\nassert 'torch' not in sys.modules\n")
    assert done.returncode == 0, done.stderr
