"""Mutation check of the controller's safety limits: every flipped comparison must fail a test.

Finds `class SafetyLimits` under hil/ (hil/control/safety.py today), and for every comparison
operator inside it makes one mutant per flip: its negation (`>` -> `<=`, `is not` -> `is`,
...) and its boundary twin (`>` -> `>=`, `<` -> `<=`, and back). Each mutant is a copy of
hil/ with that one operator changed, put first on PYTHONPATH, and the safety tests
(tests/test_safety_limits.py by default) run against it with `-x`; a mutant is killed when
they fail. The unmutated copy must pass first (else the check proves nothing). Prints one
line per mutant and exits 1 if any survived.

    python tools/mutate_safety.py [--tests tests/test_safety_limits.py] [--list]
"""

from __future__ import annotations

import argparse
import ast
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CLASS = "SafetyLimits"

_NEGATE = {ast.Gt: "<=", ast.Lt: ">=", ast.GtE: "<", ast.LtE: ">", ast.Eq: "!=", ast.NotEq: "==",
           ast.Is: "is not", ast.IsNot: "is", ast.In: "not in", ast.NotIn: "in"}
_BOUNDARY = {ast.Gt: ">=", ast.Lt: "<=", ast.GtE: ">", ast.LtE: "<"}
_TEXT = {ast.Gt: ">", ast.Lt: "<", ast.GtE: ">=", ast.LtE: "<=", ast.Eq: "==", ast.NotEq: "!=",
         ast.Is: "is", ast.IsNot: "is not", ast.In: "in", ast.NotIn: "not in"}


@dataclass(frozen=True)
class Mutant:
    line: int  # 1-based
    start: int  # column range of the operator's text on that line
    end: int
    old: str
    new: str
    where: str  # the enclosing method

    def apply(self, source: str) -> str:
        lines = source.splitlines(keepends=True)
        text = lines[self.line - 1]
        assert text[self.start:self.end] == self.old, (text, self.start, self.end, self.old)
        lines[self.line - 1] = text[:self.start] + self.new + text[self.end:]
        return "".join(lines)

    def describe(self, source: str) -> str:
        return (f"{self.where}:{self.line}: {self.old!r} -> {self.new!r}   "
                f"{source.splitlines()[self.line - 1].strip()}")


def find_source() -> Path:
    for path in sorted((ROOT / "hil").rglob("*.py")):
        if f"class {CLASS}" in path.read_text():
            return path
    raise SystemExit(f"no class {CLASS} under {ROOT / 'hil'}")


def _op_span(lines: Sequence[str], left: ast.expr, right: ast.expr, op: ast.cmpop) -> tuple[int, int, int]:
    """Line and columns of the operator between two operands (on one line)."""
    if left.end_lineno != right.lineno:
        raise ValueError("comparison split over lines")
    line = right.lineno
    seg = lines[line - 1][left.end_col_offset:right.col_offset]
    text = _TEXT[type(op)]
    # The segment holds the operator with spaces (and maybe a closing bracket).
    i = seg.find(f" {text} ")
    if i < 0:
        raise ValueError(f"operator {text!r} not found in {seg!r}")
    start = left.end_col_offset + i + 1  # type: ignore[operator]
    return line, start, start + len(text)


def mutants(source: str) -> Iterator[Mutant]:
    tree = ast.parse(source)
    lines = source.splitlines()
    cls = next(n for n in ast.walk(tree) if isinstance(n, ast.ClassDef) and n.name == CLASS)
    for fn in cls.body:
        if not isinstance(fn, ast.FunctionDef):
            continue
        for node in ast.walk(fn):
            if not isinstance(node, ast.Compare):
                continue
            operands = [node.left, *node.comparators]
            for i, op in enumerate(node.ops):
                line, start, end = _op_span(lines, operands[i], operands[i + 1], op)
                for table in (_NEGATE, _BOUNDARY):
                    new = table.get(type(op))
                    if new is not None:
                        yield Mutant(line, start, end, _TEXT[type(op)], new, fn.name)


def _run_tests(hil_copy_parent: Path, tests: Sequence[str], timeout_s: float) -> tuple[bool, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(hil_copy_parent), str(ROOT)])
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    # Run from the copy's directory: `python -m` puts the working directory first on sys.path,
    # so from ROOT the unmutated hil/ would shadow the copy.
    cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", "--rootdir", str(ROOT),
           *(str(ROOT / t) if (ROOT / t).exists() else t for t in tests)]
    try:
        r = subprocess.run(cmd, cwd=hil_copy_parent, env=env, capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return False, "timeout"
    tail = (r.stdout.strip().splitlines() or [""])[-1]
    return r.returncode == 0, tail


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tests", nargs="+", default=["tests/test_safety_limits.py"],
                   help="pytest arguments selecting the safety tests")
    p.add_argument("--list", action="store_true", help="list the mutants, run nothing")
    p.add_argument("--timeout", type=float, default=600.0, help="per mutant, s")
    args = p.parse_args(argv)
    path = find_source()
    source = path.read_text()
    rel = path.relative_to(ROOT / "hil")
    ms = list(mutants(source))
    print(f"{len(ms)} mutants of {CLASS} in {path.relative_to(ROOT)}")
    if args.list:
        for m in ms:
            print("  " + m.describe(source))
        return 0
    survived = 0
    with tempfile.TemporaryDirectory(prefix="mutate_safety_") as tmp:
        copy = Path(tmp) / "hil"
        shutil.copytree(ROOT / "hil", copy, ignore=shutil.ignore_patterns("__pycache__"))
        # The package must load from the copy (the unmutated copy passes first).
        ok, tail = _run_tests(Path(tmp), args.tests, args.timeout)
        if not ok:
            print(f"the unmutated copy fails the tests ({tail}): nothing to compare with")
            return 2
        probe = subprocess.run([sys.executable, "-c", "import hil; print(hil.__file__)"], cwd=tmp,
                               env=dict(os.environ, PYTHONPATH=os.pathsep.join([tmp, str(ROOT)])),
                               capture_output=True, text=True)
        if not probe.stdout.strip().startswith(tmp):
            print(f"hil is not imported from the copy: {probe.stdout.strip()} {probe.stderr.strip()}")
            return 2
        for n, m in enumerate(ms, 1):
            (copy / rel).write_text(m.apply(source))
            t0 = time.monotonic()
            passed, tail = _run_tests(Path(tmp), args.tests, args.timeout)
            verdict = "SURVIVED" if passed else "killed"
            survived += passed
            print(f"[{n:2d}/{len(ms)}] {verdict:8s} {time.monotonic() - t0:5.1f} s  {m.describe(source)}"
                  f"   ({tail})", flush=True)
        (copy / rel).write_text(source)
    print(f"{len(ms) - survived} of {len(ms)} mutants killed, {survived} survived")
    return 1 if survived else 0


if __name__ == "__main__":
    sys.exit(main())
