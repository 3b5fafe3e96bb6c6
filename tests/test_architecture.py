"""The dependency rules of docs/architecture.md: the layers as import-linter contracts
(pyproject.toml, run here and by CI), the rest checked on the source with `ast`: what agent and
world may import, pure kernels, one module per adapter library, the agent process's imports."""

from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("agent", "world", "protocol", "deploy")
STDLIB = frozenset(sys.stdlib_module_names)
PURE_KERNELS = (
    "agent/formation.py",
    "agent/kernel.py",
    "agent/tables.py",
    "agent/route.py",
    "agent/brain.py",
    "world/kinematics.py",
    "protocol/obstacles.py",
    "world/sensor.py",
    "world/wind.py",
    "protocol/frames.py",
)
IMPURE = frozenset({"logging", "time", "socket", "random"})


def modules(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


def rel(path: Path) -> str:
    return path.relative_to(ROOT).as_posix()


def imported(path: Path, *, top_level_only: bool = False, own: str | None = None) -> set[str]:
    """Top-level names of every module `path` imports; relative imports name its own package."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    own = rel(path).split("/")[0] if own is None else own
    names: set[str] = set()

    def visit(node: ast.AST) -> None:
        if top_level_only and isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            return
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                names.add(own)
            elif node.module:
                names.add(node.module.split(".")[0])
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    return names


def test_packages_exist() -> None:
    for package in PACKAGES:
        assert (ROOT / package / "__init__.py").is_file()
    assert len(modules("agent")) >= 6 and len(modules("world")) >= 6


@pytest.mark.parametrize("path", modules("agent") + modules("world"), ids=rel)
def test_agent_and_world_import_only_allowed_modules(path: Path) -> None:
    own = rel(path).split("/")[0]
    allowed = {"numpy", "protocol", own} | STDLIB
    if rel(path) == "world/metrics.py":
        allowed.add("scipy")
    assert imported(path) - allowed == set()


def _lint_imports(root: Path) -> subprocess.CompletedProcess[str]:
    code = "import sys, importlinter.cli as c; sys.exit(c.lint_imports(no_cache=True))"
    env = {**os.environ, "PYTHONPATH": str(root)}  # the tree under test, not an installed one
    return subprocess.run(
        [sys.executable, "-c", code], cwd=root, env=env, capture_output=True, text=True, timeout=120
    )


def test_layer_contracts_hold() -> None:
    """deploy -> agent | world -> protocol: agent and world never import each other or deploy;
    protocol imports none of the three (pyproject.toml's [tool.importlinter])."""
    out = _lint_imports(ROOT)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "1 kept, 0 broken" in out.stdout


@pytest.mark.parametrize(
    ("module", "line"),
    [
        ("agent/zz_probe.py", "import world.kinematics\n"),
        ("world/zz_probe.py", "def f():\n    from agent import brain\n"),
        ("protocol/zz_probe.py", "import deploy.cli\n"),
        ("agent/zz_probe.py", "from deploy import nodes\n"),
    ],
)
def test_layer_contracts_catch_a_wrong_import(tmp_path: Path, module: str, line: str) -> None:
    for package in PACKAGES:
        shutil.copytree(ROOT / package, tmp_path / package, ignore=shutil.ignore_patterns("*.pyc"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    (tmp_path / module).write_text(line, encoding="utf-8")
    out = _lint_imports(tmp_path)
    assert out.returncode != 0
    assert "BROKEN" in out.stdout and module.replace("/", ".").removesuffix(".py") in out.stdout


@pytest.mark.parametrize("path", modules("protocol"), ids=rel)
def test_protocol_never_imports_agent_world_deploy_at_top_level(path: Path) -> None:
    assert imported(path, top_level_only=True) & {"agent", "world", "deploy"} == set()


@pytest.mark.parametrize("path", [ROOT / p for p in PURE_KERNELS], ids=rel)
def test_pure_kernels_have_no_io_clock_logging_or_global_random(path: Path) -> None:
    assert path.is_file()
    assert imported(path) & IMPURE == set()


@pytest.mark.parametrize(
    ("library", "adapter"),
    [("zenoh", "protocol/zenoh_bus.py"), ("pymavlink", "protocol/mavlink.py")],
)
def test_exactly_one_module_imports_each_adapter_library(library: str, adapter: str) -> None:
    users = [rel(p) for pkg in PACKAGES for p in modules(pkg) if library in imported(p)]
    assert users == [adapter]


def test_only_the_clock_seam_reads_time_outside_deploy() -> None:
    """Nodes get time from a `protocol.clock.Clock`: no module of agent, world or protocol but
    the clock itself imports `time` (deploy, the composition root, builds the clocks)."""
    users = [rel(p) for pkg in ("agent", "world", "protocol") for p in modules(pkg)]
    assert [u for u in users if "time" in imported(ROOT / u)] == ["protocol/clock.py"]


def test_checker_sees_every_kind_of_import(tmp_path: Path) -> None:
    src = tmp_path / "m.py"
    src.write_text(
        "import os.path\nfrom . import sibling\nfrom numpy import linalg\n"
        "if True:\n    import zenoh\n"
        "def f():\n    import deploy.cli\n"
        "class C:\n    from time import sleep\n",
        encoding="utf-8",
    )
    assert imported(src, own="pkg") == {"os", "pkg", "numpy", "zenoh", "deploy", "time"}
    assert imported(src, own="pkg", top_level_only=True) == {"os", "pkg", "numpy", "zenoh", "time"}


def test_cli_names_every_paper_experiment() -> None:
    from deploy.cli import EXPERIMENT_NAMES
    from deploy.paper import EXPERIMENTS

    assert tuple(EXPERIMENTS) == EXPERIMENT_NAMES


def test_agent_process_imports_no_world_plotting_or_scipy() -> None:
    """An agent process is a hundred copies of itself: what it imports, it pays for in memory."""
    code = (
        "import sys; import deploy.cli as c; c.build_parser(); "
        "import deploy.nodes, agent.node, agent.route, agent.mavlink_vehicle; "
        "print(' '.join(sorted(sys.modules)))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr
    loaded = set(out.stdout.split())
    heavy = {m for m in loaded if m.split(".")[0] in {"scipy", "matplotlib", "world", "tqdm"}}
    heavy |= loaded & {"deploy.paper", "deploy.outputs", "deploy.inproc", "deploy.launcher"}
    assert not heavy, sorted(heavy)


def test_every_cited_doc_and_section_exists() -> None:
    """A docstring that cites `docs/NAME.md` (or `docs/NAME.md, "Section"`) points at a page
    (and a heading) in the repository; `NAME.md` alone must not be cited."""
    import re

    cited = re.compile(r'(docs/)?([\w-]+\.md)(?:, "([^"]+)")?')
    for pkg in PACKAGES:
        for path in modules(pkg):
            text = " ".join(path.read_text(encoding="utf-8").split())
            for docs, name, section in cited.findall(text):
                assert docs, f"{rel(path)} cites {name} without its folder"
                page = ROOT / "docs" / name
                assert page.is_file(), f"{rel(path)} cites docs/{name}"
                if section:
                    headings = [h.lstrip("#").strip() for h in page.read_text().splitlines()]
                    assert any(h.startswith(section) for h in headings), (rel(path), section)
