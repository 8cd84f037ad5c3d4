"""The runtime never imports torch: its public entry points run in a process where `import torch` fails."""
import subprocess
import sys
import textwrap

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
