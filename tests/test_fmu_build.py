"""The FMU build: cache key behaviour, self-containment (ldd, a C host without Python).

The cache tests never recompile: they prove "unchanged inputs -> no compile" with the build
module's compile counter and "changed input -> new key" on the key alone.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pytest

import plant_fmu.build as fb
from hil.model import load_arm
from hil.plant.fmu import ArmFmu

pytestmark = pytest.mark.fmu


def test_unchanged_inputs_do_not_recompile(arm_fmu_path: Path) -> None:
    calls = fb.compile_calls
    assert fb.cached_key() == fb.build_inputs().key
    t_before = arm_fmu_path.stat().st_mtime_ns
    assert fb.ensure_built() == arm_fmu_path
    assert fb.compile_calls == calls
    assert arm_fmu_path.stat().st_mtime_ns == t_before


def test_changed_inputs_change_the_key(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    base = fb.build_inputs().key
    assert fb.build_inputs().key == base  # deterministic
    # A different arm (payload merged into link 6) -> different generated header -> new key.
    assert fb.build_inputs(load_arm(payload_mass_kg=1.0)).key != base
    # Different compiler flags -> new key.
    assert fb.build_inputs(extra_flags=("-O1",)).key != base
    # A one-byte change in a C++ source -> new key.
    src = tmp_path / "src"
    shutil.copytree(fb.SRC_DIR, src)
    cpp = next(src.glob("*.cpp"))
    cpp.write_text(cpp.read_text() + "\n// changed\n")
    monkeypatch.setattr(fb, "SRC_DIR", src)
    assert fb.build_inputs().key != base


def test_generated_header_carries_the_urdf_numbers() -> None:
    arm = load_arm()
    header = fb.generate_header(arm, "x")
    # Link 2's mass and joint 3's placement come from the URDF through Pinocchio.
    assert '"joint_2", 1,' in header and "17.4" in header
    assert repr(float(arm.model.armature[1])) in header
    assert "1.08" in header


def _extract_so(fmu: Path, dest: Path) -> Path:
    with zipfile.ZipFile(fmu) as z:
        z.extractall(dest)
    return dest / "binaries" / "linux64" / "Puma560Contact.so"


def test_binary_needs_only_system_libraries(arm_fmu_path: Path, tmp_path: Path) -> None:
    so = _extract_so(arm_fmu_path, tmp_path)
    out = subprocess.run(["ldd", str(so)], capture_output=True, text=True, timeout=30, check=True).stdout
    libs = {line.split()[0] for line in out.strip().splitlines()}
    allowed = re.compile(r"^(linux-vdso\.so\.1|libc\.so\.6|libm\.so\.6|/lib64/ld-linux-x86-64\.so\.2)$")
    assert libs and all(allowed.match(lib) for lib in libs), libs


def test_c_host_runs_the_fmu_without_python(arm_fmu_path: Path, tmp_path: Path) -> None:
    import fmpy
    from fmpy import read_model_description

    so = _extract_so(arm_fmu_path, tmp_path)
    exe = tmp_path / "run_fmu"
    subprocess.run(["gcc", "-O2", f"-I{Path(fmpy.__file__).parent / 'c-code'}",
                    str(Path(fb.__file__).parent / "c_runner" / "run_fmu.c"), "-o", str(exe), "-ldl"],
                   check=True, timeout=120)
    md = read_model_description(str(arm_fmu_path))
    vr_q1 = next(v.valueReference for v in md.modelVariables if v.name == "q_1")
    res = subprocess.run([str(exe), str(so), md.guid, "200", "50.0", str(vr_q1)],
                         capture_output=True, text=True, timeout=60, env={})
    assert res.returncode == 0, res.stderr
    fields = res.stdout.split()
    q_c = np.array([float(x) for x in fields[1:7]])
    with ArmFmu(arm_fmu_path) as f:
        tau = np.array([0.0, 50.0, 0.0, 0.0, 0.0, 0.0])
        for _ in range(200):
            y = f.step(tau, 1e-3)
    np.testing.assert_array_equal(q_c, y.q_rad)  # same binary, same inputs: bit-identical
    # A wrong GUID is refused by the binary itself.
    bad = subprocess.run([str(exe), str(so), "{not-the-guid}", "1"], capture_output=True, text=True,
                         timeout=60)
    assert bad.returncode == 1 and "GUID mismatch" in bad.stderr
