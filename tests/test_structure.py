"""Structure checks of the code base (issue #17): the control step is written once, the
import graph has no circles and keeps `controller/` apart, every module says its job, and
long functions say why they are long."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
HIL = ROOT / "hil"


def _py_files(base: Path) -> list[Path]:
    return sorted(p for p in base.rglob("*.py") if "__pycache__" not in p.parts)


def _law_calls(path: Path) -> list[int]:
    """Lines of `<...>controller.update(...)` calls (AST: docstrings and comments do not count)."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) \
                and node.func.attr == "update":
            owner = node.func.value
            name = owner.attr if isinstance(owner, ast.Attribute) else getattr(owner, "id", "")
            if "controller" in name or name == "ctrl" or name == "law":
                out.append(node.lineno)
    return out


def test_the_control_law_is_called_in_exactly_one_place_in_hil() -> None:
    """`controller.update(` is called once in hil/: in the one control step."""
    hits = [(p.relative_to(ROOT).as_posix(), n) for p in _py_files(HIL) for n in _law_calls(p)]
    assert [h[0] for h in hits] == ["hil/control/step.py"], hits


def test_the_law_call_check_finds_a_call() -> None:
    """The check above can fail: it sees a call written the usual ways."""
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        f = Path(d) / "m.py"
        f.write_text("def f(controller, self, m):\n    controller.update(m)\n    self.controller.update(m)\n")
        assert _law_calls(f) == [2, 3]


# --------------------------------------------------------------------------- import graph


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path, known: set[str], *, module_level_only: bool = False) -> set[str]:
    """Modules `path` imports: `import a.b`, `from a.b import c` (-> a.b.c when that is a
    module of `known`); blocks under `if TYPE_CHECKING:` do not count; with
    `module_level_only`, imports inside functions do not either."""
    out: set[str] = set()

    def visit(node: ast.AST) -> None:
        for ch in ast.iter_child_nodes(node):
            if isinstance(ch, ast.If) and "TYPE_CHECKING" in ast.unparse(ch.test):
                continue
            if module_level_only and isinstance(ch, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            if isinstance(ch, ast.Import):
                out.update(a.name for a in ch.names)
            elif isinstance(ch, ast.ImportFrom) and ch.module and ch.level == 0:
                for a in ch.names:
                    sub = f"{ch.module}.{a.name}"
                    out.add(sub if sub in known else ch.module)
            visit(ch)

    visit(ast.parse(path.read_text()))
    return out


def _graph(base: Path) -> dict[str, set[str]]:
    files = {_module_name(p): p for p in _py_files(base)}
    known = set(files)
    return {m: {i for i in _imports(p, known) if i in known and i != m} for m, p in files.items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_circles_in_hil() -> None:
    assert _cycles(_graph(HIL)) == []


def test_the_cycle_finder_finds_a_circle() -> None:
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


# What controller/ may use of hil/ (issue #17: "nothing from hil/ but types and model"):
# the shared types (`Measurement`, the `ControllerConfig` schema), the arm model, and the
# error tree. `hil.errors` is allowed because it is a types-level leaf: exception classes
# only, importing nothing but the standard library (checked below), and the laws raise its
# `ConfigError` so that the CLI's `HilError` handling covers them.
CONTROLLER_MAY_IMPORT = {"hil.types", "hil.model", "hil.errors"}


def _bad_controller_imports(base: Path) -> set[tuple[str, str]]:
    known = {_module_name(p) for p in _py_files(HIL)} | {"hil"}
    return {(p.relative_to(base).as_posix(), i) for p in _py_files(base)
            for i in _imports(p, known) if (i == "hil" or i.startswith("hil.")) and i not in CONTROLLER_MAY_IMPORT}


def test_controller_imports_only_types_model_and_errors_from_hil() -> None:
    bad = _bad_controller_imports(ROOT / "controller")
    assert not bad, f"controller/ imports from hil/ beyond {sorted(CONTROLLER_MAY_IMPORT)}: {sorted(bad)}"


def test_the_controller_import_check_can_fail(tmp_path: Path) -> None:
    (tmp_path / "m.py").write_text('"""doc."""\nfrom hil.scenario import ControllerConfig\nfrom hil.types import Measurement\n')
    assert {i for _, i in _bad_controller_imports(tmp_path)} == {"hil.scenario"}


def test_what_controller_may_import_is_a_leaf() -> None:
    """`hil.errors` imports nothing; `hil.types` and `hil.model` only `hil.errors` (of hil/),
    so allowing them does not let the rest of hil/ in through the back door."""
    known = {_module_name(p) for p in _py_files(HIL)} | {"hil"}
    for mod in CONTROLLER_MAY_IMPORT:
        path = ROOT / (mod.replace(".", "/") + ".py")
        deps = {i for i in _imports(path, known) if i == "hil" or i.startswith("hil.")}
        assert deps <= {"hil.errors"} - {mod}, (mod, deps)


def test_import_controller_loads_no_bus_no_scenario_and_no_transport() -> None:
    """In a fresh interpreter: `import controller` pulls in neither python-can, Zenoh, the
    scenario loader nor hil.transport (the laws stay pure and quick to load)."""
    import subprocess
    import sys

    code = ("import sys, controller; print(' '.join(sorted(m for m in sys.modules if m.split('.')[0] "
            "in ('can', 'zenoh') or m == 'hil.scenario' or m.startswith(('hil.transport', 'hil.config')))))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.split() == [], out.stdout


def test_no_module_of_hil_outside_apps_imports_controller_at_module_level() -> None:
    """The runtimes get the law injected; only the programs (hil/apps) build one, and only
    inside a function (a plant process never loads the controller)."""
    bad = [_module_name(p) for p in _py_files(HIL) if "apps" not in p.relative_to(HIL).parts
           and any(i == "controller" or i.startswith("controller.")
                   for i in _imports(p, set(), module_level_only=True))]
    assert not bad, bad


def test_the_module_level_check_sees_a_top_level_import(tmp_path: Path) -> None:
    f = tmp_path / "m.py"
    f.write_text('"""doc."""\nimport controller\n\n\ndef g():\n    from controller import x\n')
    assert _imports(f, set(), module_level_only=True) == {"controller"}
    f.write_text('"""doc."""\n\n\ndef g():\n    from controller import x\n')
    assert _imports(f, set(), module_level_only=True) == set()


# --------------------------------------------------------------- declared, not sniffed

_BATCH_NAMES = {"send_batch", "recv_batch", "wait_for_peer"}


def _sniffs(path: Path) -> list[str]:
    """`getattr(x, "send_batch" | "recv_batch" | "wait_for_peer", ...)`, the same with
    `hasattr(`, and any `._filters` (python-can's private attribute) in `path`."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) \
                and node.func.id in ("getattr", "hasattr") and len(node.args) >= 2 \
                and isinstance(node.args[1], ast.Constant) and node.args[1].value in _BATCH_NAMES:
            out.append(f"{path.name}:{node.lineno} {node.func.id}(..., {node.args[1].value!r})")
        elif isinstance(node, ast.Attribute) and node.attr == "_filters":
            out.append(f"{path.name}:{node.lineno} ._filters")
    return out


def test_the_batch_interface_is_declared_not_sniffed_outside_hil_transport() -> None:
    """Outside hil/transport the batch interface is reached through `hil.transport.batch`
    (`send_batch`, `recv_batch`, `wait_for_peer`, chosen by the declared `BatchBus` type),
    never by looking for attributes, and nothing reads python-can's private `_filters`."""
    files = [p for base in ("hil", "controller", "plant_fmu", "tools", "bench", "tests")
             for p in _py_files(ROOT / base) if (HIL / "transport") not in p.parents]
    bad = [f"{p.relative_to(ROOT).as_posix()}: {s}" for p in files for s in _sniffs(p)]
    assert not bad, bad


def test_the_sniff_check_can_fail(tmp_path: Path) -> None:
    f = tmp_path / "m.py"
    f.write_text('"""doc."""\n\n\ndef f(bus):\n    w = getattr(bus, "wait_for_peer", None)\n'
                 '    if hasattr(bus, "send_batch"):\n        pass\n    return bus._filters\n')
    assert len(_sniffs(f)) == 3
    f.write_text('"""doc."""\n\n\ndef f(bus):\n    return getattr(bus, "channel_info", None)\n')
    assert _sniffs(f) == []


def _app_imports(path: Path, apps: set[str]) -> set[str]:
    """The app modules (`hil.apps.<name>`, name not starting with `_`) that `path` imports,
    at any depth, also through `importlib.import_module("hil.apps.<name>")`."""
    out = {i for i in _imports(path, apps) if i in apps}
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant) \
                and isinstance(node.func, (ast.Attribute, ast.Name)) \
                and (node.func.attr if isinstance(node.func, ast.Attribute) else node.func.id) == "import_module" \
                and node.args[0].value in apps:
            out.add(node.args[0].value)
    return out


def _app_modules() -> set[str]:
    return {_module_name(p) for p in (HIL / "apps").glob("*.py")
            if not p.name.startswith("_")}


def test_no_app_imports_another_app() -> None:
    """A program of hil/apps imports no other program; what two of them share lives in a
    helper module of hil/apps whose name starts with `_` (`_supervisor`, `_simulate`, ...).
    Nor do the helpers, or the rest of hil/, import a program (hil/cli.py, which dispatches
    to them by name, aside)."""
    apps = _app_modules()
    bad = [(_module_name(p), sorted(_app_imports(p, apps) - {_module_name(p)}))
           for p in _py_files(HIL) if p.name != "cli.py"]
    bad = [b for b in bad if b[1]]
    assert not bad, bad


def test_the_app_import_check_can_fail(tmp_path: Path) -> None:
    apps = {"hil.apps.run", "hil.apps.sim", "hil.apps.report"}
    f = tmp_path / "m.py"
    f.write_text('"""doc."""\nimport importlib\n\nfrom hil.apps import _common\n\n\ndef f():\n'
                 '    from hil.apps import run as run_app\n    from hil.apps.sim import run_one\n'
                 '    return importlib.import_module("hil.apps.report")\n')
    assert _app_imports(f, apps) == apps
    f.write_text('"""doc."""\nfrom hil.apps._common import setup_logging\n')
    assert _app_imports(f, apps) == set()


# ----------------------------------------------------------------------- docs in the code


def test_every_module_opens_with_a_docstring() -> None:
    missing = [p.relative_to(ROOT).as_posix() for base in ("hil", "controller", "plant_fmu", "tools", "bench")
               for p in _py_files(ROOT / base) if not ast.get_docstring(ast.parse(p.read_text()))]
    assert not missing, missing


MAX_FUNCTION_LINES = 60
REASON = "# long function:"


def _long_without_reason(path: Path) -> list[str]:
    """Functions over MAX_FUNCTION_LINES lines without a `# long function: why` comment on
    the line above them (above their decorators)."""
    lines = path.read_text().splitlines()
    out = []
    for node in ast.walk(ast.parse("\n".join(lines))):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.end_lineno is not None \
                and node.end_lineno - node.lineno + 1 > MAX_FUNCTION_LINES:
            first = min([node.lineno] + [d.lineno for d in node.decorator_list])
            above = lines[first - 2].strip() if first >= 2 else ""
            if not (above.startswith(REASON) and len(above) > len(REASON) + 3):
                out.append(f"{path.as_posix()}:{node.lineno} {node.name} "
                           f"({node.end_lineno - node.lineno + 1} lines)")
    return out


def test_no_long_function_in_hil_controller_or_plant_fmu_without_a_reason_next_to_it() -> None:
    bad = [f for base in (HIL, ROOT / "controller", ROOT / "plant_fmu")
           for p in _py_files(base) for f in _long_without_reason(p)]
    assert not bad, f"split these or say why next to them ({REASON} ...): {bad}"


def test_the_long_function_check_can_fail(tmp_path: Path) -> None:
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_FUNCTION_LINES))
    f = tmp_path / "m.py"
    f.write_text(f'"""doc."""\n\n\ndef f():\n{body}\n')
    assert len(_long_without_reason(f)) == 1
    f.write_text(f'"""doc."""\n\n\n{REASON} a reason.\ndef f():\n{body}\n')
    assert _long_without_reason(f) == []


# ------------------------------------------------------------------------ doc references

_PATH_RE = re.compile(r"(?<![\w./-])((?:hil|docs|tests|bench|tools|controller|plant_fmu)/[\w./-]*\w)")
_OUTSIDE_RE = re.compile(r"\.\./shared|/work/|[a-z]+-notes\b")


# Words of the docs that look like paths but are not: the Zenoh key prefix and the
# placeholder of "run one test file".
_NOT_PATHS = {"hil/can", "tests/test_x.py"}


def _doc_files() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def test_every_path_the_docs_name_is_in_the_repository() -> None:
    """Paths like `hil/control/step.py` or `docs/contracts.md` in README.md and docs/
    resolve (globs and generated outputs under out/ and build/ aside)."""
    missing = []
    for doc in _doc_files():
        for n, line in enumerate(doc.read_text().splitlines(), 1):
            for m in _PATH_RE.finditer(line):
                path = m.group(1).rstrip(".")
                if "*" in path or "<" in path or path in _NOT_PATHS:
                    continue
                if not (ROOT / path).exists():
                    missing.append(f"{doc.name}:{n}: {path}")
    assert not missing, missing


def test_no_doc_or_code_refers_to_notes_outside_the_repository() -> None:
    bad = [f"{p.relative_to(ROOT)}:{n}" for p in [*_doc_files(), *_py_files(HIL), *_py_files(ROOT / "controller"),
                                                  *_py_files(ROOT / "tests"), *_py_files(ROOT / "bench")]
           if p.name != "test_structure.py"
           for n, line in enumerate(p.read_text().splitlines(), 1) if _OUTSIDE_RE.search(line)]
    assert not bad, bad
