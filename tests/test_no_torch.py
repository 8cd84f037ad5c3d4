"""The runtime never imports torch: its public entry points run in a process where `import torch` fails."""
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

# Installed first in the child process: any attempt to import torch (or a torch submodule) raises.
BLOCK_TORCH = textwrap.dedent("""
    import importlib.abc, sys
    class _NoTorch(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name == "torch" or name.startswith("torch."):
                raise ImportError("torch is blocked in this process: the runtime must not need it")
            return None
    sys.meta_path.insert(0, _NoTorch())
    for m in [m for m in sys.modules if m == "torch" or m.startswith("torch.")]:
        del sys.modules[m]
""")


def run_without_torch(code: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", BLOCK_TORCH + textwrap.dedent(code)],
                          capture_output=True, text=True, timeout=timeout)


def test_blocker_really_blocks_torch():
    r = run_without_torch("import torch")
    assert r.returncode != 0 and "torch is blocked" in r.stderr


def test_every_runtime_module_imports_without_torch():
    r = run_without_torch("""
        import pkgutil, importlib, rgbd_reloc.runtime as rt
        names = [m.name for m in pkgutil.walk_packages(rt.__path__, "rgbd_reloc.runtime.")]
        for n in names:
            importlib.import_module(n)
        assert "torch" not in sys.modules
        print(len(names), "modules")
    """)
    assert r.returncode == 0, r.stderr
    assert int(r.stdout.split()[0]) >= 5


def test_frames_cli_runs_without_torch(tum_dir, tmp_path):
    r = run_without_torch(f"""
        from rgbd_reloc.runtime.cli.frames import main
        assert main(["info", {str(tum_dir)!r}]) == 0
        assert main(["convert", {str(tum_dir)!r}, {str(tmp_path / 'n')!r}]) == 0
        assert "torch" not in sys.modules
    """)
    assert r.returncode == 0, r.stderr
    assert "frames        30" in r.stdout


def test_no_runtime_source_imports_torch_or_the_export_side():
    """Not even lazily inside a function: the data flows export -> runtime, never back (DESIGN.md)."""
    import ast
    from pathlib import Path
    root = Path(__file__).resolve().parents[1] / "runtime"
    bad = []
    for path in sorted(root.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                depth = len(path.relative_to(root).parts)     # runtime/x.py: 1, runtime/cli/x.py: 2
                if node.level == 0:
                    names = [node.module or ""]
                elif node.level > depth:                       # climbs out of runtime: a sibling package
                    names = ["rgbd_reloc." + (node.module or "")]
                else:
                    continue
            else:
                continue
            for n in names:
                if n == "torch" or n.startswith("torch.") or n.startswith("rgbd_reloc.export"):
                    bad.append(f"{path.relative_to(root.parent)}:{node.lineno} imports {n}")
    assert not bad, bad


# The runtime's layers, bottom first (DESIGN.md "Layout", docs/INTERFACES.md): a module may import
# from its own layer and the ones before it, never from a later one. device/, ros/, bench/ and cli/ are
# leaves: nothing before them imports them. runtime/__init__.py (the public API) may import any
# layer but the leaves.
LAYERS = ("core", "io", "inference", "features", "map", "retrieval", "pose", "config", "mapping", "localizer",
          "eval", "runner", "device", "ros", "bench", "cli")
LEAVES = ("device", "ros", "bench", "cli")


def _runtime_imports(path, root):
    """(line, absolute module) of every rgbd_reloc.runtime import in one file, lazy ones included."""
    import ast
    rel = path.relative_to(root)
    me = ["rgbd_reloc", "runtime", *rel.with_suffix("").parts]
    package = me[:-1] if rel.name != "__init__.py" else me[:-1]
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            mods = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0:
                base = node.module or ""
            else:
                base = ".".join(package[: len(package) - node.level + 1] + ([node.module] if node.module else []))
            # "from . import x" names a module: the module is the one imported
            mods = [f"{base}.{a.name}" if node.module is None else base for a in node.names]
        else:
            continue
        for m in mods:
            if m.startswith("rgbd_reloc.runtime"):
                yield node.lineno, m


def _layer(module: str) -> str | None:
    parts = module.split(".")
    return parts[2] if len(parts) > 2 else None


def test_runtime_imports_follow_the_layers():
    from pathlib import Path
    root = Path(__file__).resolve().parents[1] / "runtime"
    rank = {name: i for i, name in enumerate(LAYERS)}
    bad, seen = [], set()
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root)
        mine = rel.parts[0].removesuffix(".py")
        for line, target in _runtime_imports(path, root):
            theirs = _layer(target)
            if theirs is None:                      # the package itself: only its __init__'s API
                bad.append(f"{rel}:{line} imports the package rgbd_reloc.runtime (import a layer instead)")
                continue
            assert theirs in rank, f"{rel}:{line}: {target} is in no layer; add it to LAYERS"
            seen.add(theirs)
            if mine == "__init__":
                if theirs in LEAVES:
                    bad.append(f"{rel}:{line}: the public API imports the leaf {target}")
            elif rank[theirs] > rank[mine]:
                bad.append(f"{rel}:{line}: {mine} imports {target}, a later layer ({theirs})")
    assert not bad, "\n".join(bad)
    assert len(seen) >= len(LAYERS) - 3        # the walk really found the imports


def test_every_runtime_module_is_in_a_layer():
    from pathlib import Path
    root = Path(__file__).resolve().parents[1] / "runtime"
    tops = {p.relative_to(root).parts[0].removesuffix(".py") for p in root.rglob("*.py")}
    assert tops - {"__init__"} == set(LAYERS), sorted(tops ^ set(LAYERS))


def _graph(pkg_dir, pkg_name):
    """module -> set of modules of the same package it imports (lazy imports included)."""
    import ast
    g = {}
    for path in sorted(pkg_dir.rglob("*.py")):
        rel = path.relative_to(pkg_dir).with_suffix("")
        parts = [p for p in rel.parts if p != "__init__"]
        me = ".".join([pkg_name, *parts])
        package = me.split(".") if path.name == "__init__.py" else me.split(".")[:-1]
        deps = g.setdefault(me, set())
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ImportFrom):
                base = node.module or "" if node.level == 0 else ".".join(
                    package[: len(package) - node.level + 1] + ([node.module] if node.module else []))
                for a in node.names:
                    cand = f"{base}.{a.name}"
                    deps.add(cand if (pkg_dir / Path(*cand.split(".")[2:])).with_suffix(".py").is_file() else base)
            elif isinstance(node, ast.Import):
                deps.update(a.name for a in node.names)
        deps.discard(me)
        g[me] = {d for d in deps if d.startswith(pkg_name + ".")}
    return g


def _cycles(g):
    """One module list per import cycle found (depth-first search)."""
    out, state = [], {}

    def visit(n, stack):
        state[n] = 1
        for d in sorted(g.get(n, ())):
            if state.get(d) == 1:
                out.append(stack[stack.index(d):] + [d])
            elif d in g and not state.get(d):
                visit(d, stack + [d])
        state[n] = 2
    for n in sorted(g):
        if not state.get(n):
            visit(n, [n])
    return out


@pytest.mark.parametrize("side", ["runtime", "export"])
def test_no_import_cycles(side):
    """Data flows one way: no module imports one that (directly or not) imports it back, not even lazily."""
    root = Path(__file__).resolve().parents[1] / side
    g = _graph(root, f"rgbd_reloc.{side}")
    assert len(g) > 10
    cycles = _cycles(g)
    assert not cycles, "\n".join(" -> ".join(c) for c in cycles)


def test_export_cli_is_a_leaf():
    root = Path(__file__).resolve().parents[1] / "export"
    g = _graph(root, "rgbd_reloc.export")
    users = sorted(m for m, deps in g.items() if "rgbd_reloc.export.cli" in deps)
    assert not users, users
