"""The package's shape: its modules import each other without a cycle, every
console script of pyproject.toml is a command that runs, and importing the
package points Dr.Jit at libLLVM only when nothing else did."""

from __future__ import annotations

import ast
import os
import pathlib
import re
import subprocess
import sys

import pytest

from conftest import ROOT

PACKAGE = ROOT / "python" / "pbrdf_mitsuba"
SCENE = str(ROOT / "scenes" / "sphere.xml")


def _modules() -> dict[str, pathlib.Path]:
    out = {}
    for f in sorted(PACKAGE.rglob("*.py")):
        parts = f.relative_to(PACKAGE.parent).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    return out


def import_graph() -> dict[str, set[str]]:
    """Module → the package's modules it imports, at any depth of its code
    (a function-level import closes a cycle as surely as a top-level one)."""
    modules = _modules()
    graph = {}
    for name, f in modules.items():
        package = name if f.name == "__init__.py" else name.rpartition(".")[0]
        deps = set()
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.Import):
                deps |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(up + ([base] if base else []))
                # `from X import m` imports the module X.m where m is one.
                deps |= {f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names}
        graph[name] = {d for d in deps if d in modules and d != name}
    return graph


def cycle(graph) -> list[str] | None:
    """One import cycle of ``graph``, or None."""
    state = {}

    def visit(m, path):
        state[m] = "open"
        for d in sorted(graph[m]):
            if state.get(d) == "open":
                return path[path.index(d):] + [d]
            if d not in state and (found := visit(d, path + [d])):
                return found
        state[m] = "done"
        return None

    for m in sorted(graph):
        if m not in state and (found := visit(m, [m])):
            return found
    return None


def test_the_modules_import_each_other_without_a_cycle():
    graph = import_graph()
    assert {"pbrdf_mitsuba.rig", "pbrdf_mitsuba.replica", "pbrdf_mitsuba.geometry"} <= graph.keys()
    assert "pbrdf_mitsuba.rig" in graph["pbrdf_mitsuba.replica"]  # the checker sees function-level imports
    assert cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert cycle(graph) is None, " → ".join(cycle(graph))


def scripts() -> dict[str, str]:
    """pyproject.toml's [project.scripts] (read by hand: tomllib is Python ≥ 3.11)."""
    section = (ROOT / "pyproject.toml").read_text().split("\n[project.scripts]\n", 1)[1].split("\n[", 1)[0]
    return dict(re.findall(r'^([\w-]+) = "([\w.]+:\w+)"$', section, re.M))


def entry_point(spec: str):
    import importlib

    module, _, function = spec.partition(":")
    return module, getattr(importlib.import_module(module), function)


@pytest.mark.parametrize("name", ["pbrdf-render", "pbrdf-rig", "pbrdf-table", "pbrdf-acquire", "pbrdf-calibrate",
                                  "pbrdf-testing"])
def test_every_command_has_a_console_script_that_answers_help(name, capsys, monkeypatch):
    """What the installed script calls (the package is not reinstalled here,
    so its function is called directly): --help exits 0 with a usage line,
    and its module runs with ``python -m`` too (a __main__ or a guarded main)."""
    module, main = entry_point(scripts()[name])
    monkeypatch.setattr(sys, "argv", [f"/venv/bin/{name}"])
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0 and "usage:" in capsys.readouterr().out
    source = _modules()[module].read_text()
    assert module.endswith("__main__") or 'if __name__ == "__main__":' in source


def test_console_scripts_are_exactly_the_commands():
    assert sorted(scripts()) == ["pbrdf-acquire", "pbrdf-calibrate", "pbrdf-render", "pbrdf-rig", "pbrdf-table",
                                 "pbrdf-testing"]


def test_pbrdf_render_is_the_render_subcommand(tmp_path, capsys, monkeypatch):
    """pbrdf-render SCENE ≡ python -m pbrdf_mitsuba render SCENE: the same
    refusals (one line, status 2, named after the command) and a render."""
    from pbrdf_mitsuba.__main__ import main

    _, render = entry_point(scripts()["pbrdf-render"])
    for call, prog in ((render, "pbrdf-render"), (lambda a: main(["render", *a]), "python -m pbrdf_mitsuba render")):
        with pytest.raises(SystemExit) as e:
            call([SCENE, "--spp", "0"])
        err = capsys.readouterr().err.strip().splitlines()
        assert e.value.code == 2 and len(err) == 1 and err[0].startswith(f"{prog}: error:") and "--spp" in err[0], err
    assert render([SCENE, "--variant", "scalar_rgb", "--res", "8", "--spp", "2", "--out", str(tmp_path / "x")]) == 0
    assert (tmp_path / "x.exr").stat().st_size > 0 and (tmp_path / "x.png").stat().st_size > 0


def test_the_rig_command_is_named_as_it_was_called(capsys, monkeypatch):
    from pbrdf_mitsuba.rig.__main__ import main

    for argv0, prog in (("/venv/bin/pbrdf-rig", "pbrdf-rig"), ("/x/rig/__main__.py", "python -m pbrdf_mitsuba.rig")):
        monkeypatch.setattr(sys, "argv", [argv0])
        with pytest.raises(SystemExit) as e:
            main(["run", "--material", SCENE, "--res", "0"])
        err = capsys.readouterr().err.strip()
        assert e.value.code == 2 and err.startswith(f"{prog} run: error: argument --res"), err


def test_libllvm_is_found_only_as_an_existing_file(tmp_path):
    import pbrdf_mitsuba

    (tmp_path / "libLLVM-19.so").symlink_to(tmp_path / "gone.so")
    real = tmp_path / "lib" / "libLLVM-19.so.1"
    real.parent.mkdir()
    real.write_bytes(b"")
    assert pbrdf_mitsuba._find_libllvm([str(tmp_path / "libLLVM-19.so")]) is None
    assert pbrdf_mitsuba._find_libllvm([str(tmp_path / "libLLVM-19.so"), str(tmp_path / "*/libLLVM-19.so*")]) == str(real)


def test_importing_the_package_leaves_a_set_drjit_libllvm_path_alone():
    def after_import(env):
        code = "import os, pbrdf_mitsuba; print(os.environ.get('DRJIT_LIBLLVM_PATH'))"
        r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        return r.stdout.strip().splitlines()[-1]

    env = {k: v for k, v in os.environ.items() if k != "DRJIT_LIBLLVM_PATH"}
    assert after_import({**env, "DRJIT_LIBLLVM_PATH": "/opt/llvm/libLLVM.so"}) == "/opt/llvm/libLLVM.so"
    import pbrdf_mitsuba

    assert after_import(env) == str(pbrdf_mitsuba._find_libllvm())
