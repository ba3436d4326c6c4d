"""The package has no import cycles (``tools/import_cycles.py``), and that tool finds them."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TOOL = REPO / "tools" / "import_cycles.py"


def _tool():
    spec = importlib.util.spec_from_file_location("import_cycles", TOOL)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _tree(root: Path, files: dict[str, str]) -> Path:
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return root


def test_package_has_no_import_cycles():
    cycles = _tool().find_cycles(REPO)
    assert cycles == [], "\n".join(" -> ".join(path) for _, path in cycles)


def test_finds_a_cycle_through_type_checking_and_relative_imports(tmp_path):
    root = _tree(tmp_path, {
        "labelfactory/__init__.py": "",
        "labelfactory/pkg/__init__.py": "from labelfactory.pkg.a import A\n",
        "labelfactory/pkg/a.py": "from .b import B\nA = 1\n",
        "labelfactory/pkg/b.py": ("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
                                  "    from labelfactory.pkg import c\nB = 2\n"),
        "labelfactory/pkg/c.py": "def f():\n    from . import a\n",
        "labelfactory/pkg/d.py": "import labelfactory.pkg.a\nimport numpy\n",
        "stages/__init__.py": "",
        "stages/s.py": "from labelfactory.stages import t\n",
        "stages/t.py": "import labelfactory.stages.s as s\n",
    })
    tool = _tool()
    graph = tool.import_graph(root)
    assert graph["labelfactory.pkg.a"] == {"labelfactory.pkg.b"}
    assert graph["labelfactory.pkg.b"] == {"labelfactory.pkg.c"}
    assert graph["labelfactory.pkg.c"] == {"labelfactory.pkg.a"}
    assert graph["labelfactory.pkg.d"] == {"labelfactory.pkg.a"}
    assert graph["labelfactory.pkg"] == {"labelfactory.pkg.a"}
    cycles = tool.find_cycles(root)
    assert sorted(members for members, _ in cycles) == [
        ["labelfactory.pkg.a", "labelfactory.pkg.b", "labelfactory.pkg.c"],
        ["labelfactory.stages.s", "labelfactory.stages.t"],
    ]
    for members, path in cycles:
        assert path[0] == path[-1] and set(path) == set(members)
        assert all(b in graph[a] for a, b in zip(path, path[1:]))


def test_command_line_exit_status(tmp_path):
    clean = _tree(tmp_path / "clean", {"labelfactory/__init__.py": "", "labelfactory/x.py": "import os\n"})
    cyclic = _tree(tmp_path / "cyclic", {"labelfactory/__init__.py": "",
                                         "labelfactory/x.py": "import labelfactory.x\n"})
    run = lambda root: subprocess.run([sys.executable, str(TOOL), "--root", str(root)],  # noqa: E731
                                      capture_output=True, text=True)
    ok, bad, missing = run(clean), run(cyclic), run(tmp_path / "nowhere")
    assert ok.returncode == 0 and "0 import cycle(s)" in ok.stdout
    assert bad.returncode == 1 and "labelfactory.x -> labelfactory.x" in bad.stdout
    assert missing.returncode == 2 and "--root" in missing.stderr
