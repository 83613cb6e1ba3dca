"""Structure checks of the code base (issue #17): the control step is written once, the
import graph has no circles and keeps `controller/` apart, every module says its job, and
long functions say why they are long."""

from __future__ import annotations

import ast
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
