"""`hil build-fmu`: build the arm + contact FMU `build/fmu/Puma560Contact.fmu`, cached.

The FMU's arm is generated, not written: this module loads the one URDF through
`hil.model.load_arm()` and writes a C++ header with every joint's placement, spatial
inertia, armature and the tool frame, plus the variable table; `plant_fmu/src/*.cpp`
builds a `pinocchio::Model` from it and compiles header-only against the `pin` wheel's
headers (Pinocchio, Boost, Eigen from `cmeel.prefix/include`) into one shared object that
links only libc/libm (libstdc++ and libgcc are linked statically). modelDescription.xml
is written from the same variable list (`VARIABLES`), so value references, start values,
units and descriptions cannot disagree between the XML and the binary.

The compile takes about 20-30 s of one core, so the result is cached under a sha256 of
every input (C++ sources, generated header and XML, this file, compiler flags, compiler
version, Pinocchio version). An unchanged key reuses `build/fmu/Puma560Contact.fmu`.
"""

from __future__ import annotations

import argparse
import fcntl
import hashlib
import logging
import os
import shutil
import subprocess
import sys
import tempfile
import time
import uuid
import zipfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import escape

import numpy as np

from hil.errors import FmuError
from hil.model import N_JOINTS, ArmModel, load_arm

log = logging.getLogger(__name__)

MODEL_IDENTIFIER = "Puma560Contact"
REPO = Path(__file__).resolve().parent.parent
SRC_DIR = Path(__file__).resolve().parent / "src"
DEFAULT_OUT_DIR = REPO / "build" / "fmu"
CXX = os.environ.get("CXX", "g++")
CXX_FLAGS: tuple[str, ...] = (
    "-std=c++17", "-O3", "-DNDEBUG", "-DEIGEN_NO_DEBUG", "-fPIC", "-shared",
    "-fvisibility=hidden", "-fvisibility-inlines-hidden",
    # Pinocchio's CMake config exports these; without them boost::variant does not compile.
    "-DBOOST_MPL_LIMIT_LIST_SIZE=30", "-DBOOST_MPL_LIMIT_VECTOR_SIZE=30",
    "-DBOOST_MPL_CFG_NO_PREPROCESSED_HEADERS",
    # Scalar Eigen: with the arm's small fixed-size 3-, 6- and 6x6 matrices one RK4 stage is 30 %
    # faster without Eigen's SSE2 packets (more instructions, but they run faster; docs/fmu.md
    # "Cost"). It only changes code generation inside this one translation unit; no Eigen type
    # crosses the FMI API. Plain x86-64 (no -march): x86-64-v2 gained nothing measurable on top,
    # v3 (AVX2) was slower.
    "-DEIGEN_DONT_VECTORIZE",
    "-w",  # Boost/Pinocchio header warnings drown the useful output
)
LINK_FLAGS: tuple[str, ...] = (
    "-static-libstdc++", "-static-libgcc", "-Wl,--exclude-libs,ALL", "-Wl,-z,defs", "-Wl,-s",
)

# Number of times this process ran the compiler: the cache test asserts it stays 0.
compile_calls = 0


@dataclass(frozen=True)
class Var:
    """One FMU variable; `VARIABLES` order within a type is its value reference."""

    name: str
    type: str  # "Real" | "Integer" | "Boolean"
    causality: str  # "input" | "parameter" | "output"
    unit: str  # "" for Integer/Boolean (FMI 2 gives them no unit)
    description: str
    start: float | int | bool | None = None


def _six(prefix: str, causality: str, unit: str, desc: str, start: float | None = None) -> list[Var]:
    return [Var(f"{prefix}_{i}", "Real", causality, unit, desc.format(i=i), start)
            for i in range(1, N_JOINTS + 1)]


def _xyz(prefix: str, unit: str, desc: str, suffixes: str = "xyz") -> list[Var]:
    return [Var(f"{prefix}_{a}", "Real", "output", unit, desc.format(a=a)) for a in suffixes]


VARIABLES: tuple[Var, ...] = (
    *_six("tau", "input", "N.m", "joint {i} torque command", 0.0),
    Var("env_surface_pos", "Real", "input", "m", "surface position x_e along its normal (world)", 0.0),
    Var("env_surface_vel", "Real", "input", "m/s", "surface velocity along its normal", 0.0),
    Var("env_stiffness", "Real", "input", "N/m", "surface stiffness K_e (eq. 34), >= 0", 0.0),
    Var("env_damping", "Real", "input", "N.s/m", "surface damping B_e (eq. 34), >= 0", 0.0),
    # -- parameters (VR_PARAM_BEGIN) --
    Var("env_normal_x", "Real", "parameter", "1", "surface normal n, world x (normalised at init)", 0.0),
    Var("env_normal_y", "Real", "parameter", "1", "surface normal n, world y (normalised at init)", 1.0),
    Var("env_normal_z", "Real", "parameter", "1", "surface normal n, world z (normalised at init)", 0.0),
    *_six("friction_viscous", "parameter", "N.m.s/rad", "joint {i} viscous friction, >= 0", 0.0),
    *_six("friction_coulomb", "parameter", "N.m", "joint {i} Coulomb friction (tanh-smoothed), >= 0", 0.0),
    Var("friction_coulomb_vel_eps", "Real", "parameter", "rad/s",
        "velocity scale of the Coulomb smoothing tanh(v/eps), > 0", 1e-3),
    Var("payload_mass", "Real", "parameter", "kg", "point-mass payload at the tool point, >= 0", 0.0),
    Var("gravity", "Real", "parameter", "m/s2", "gravitational acceleration along -z world", 9.81),
    Var("h_internal", "Real", "parameter", "s",
        "internal integration step; doStep takes ceil(dt/h_internal) equal sub-steps, > 0", 1e-4),
    *_six("q0", "parameter", "rad", "joint {i} initial position", 0.0),
    *_six("dq0", "parameter", "rad/s", "joint {i} initial velocity", 0.0),
    # -- outputs (VR_PARAM_END) --
    *_six("q", "output", "rad", "joint {i} position"),
    *_six("dq", "output", "rad/s", "joint {i} velocity"),
    *_six("ddq", "output", "rad/s2", "joint {i} acceleration at the current state and inputs"),
    *_six("tau_applied", "output", "N.m", "joint {i} torque driving the joint: command minus friction"),
    *_xyz("f_W", "N", "contact force of the tool on the environment, world {a}"),
    *_xyz("m_W", "N.m", "contact moment of the tool on the environment about the tool point, world {a}"),
    *_xyz("f_S", "N", "contact force of the tool on the environment, sensor (tool) frame {a}"),
    *_xyz("m_S", "N.m", "contact moment about the tool point, sensor (tool) frame {a}"),
    *_xyz("p_WE", "m", "tool point position, world {a}"),
    *_xyz("quat_WE", "1", "tool orientation quaternion (w >= 0), component {a}", suffixes="wxyz"),
    *_xyz("v_WE", "m/s", "tool point linear velocity, world {a}"),
    Var("penetration", "Real", "output", "m",
        "penetration dx = side*(n.p_WE - x_e); negative when not in contact"),
    Var("energy_kinetic", "Real", "output", "J", "kinetic energy incl. rotor (armature) energy"),
    Var("energy_potential", "Real", "output", "J", "gravitational potential energy (zero at z = 0)"),
    Var("env_material_side", "Integer", "parameter", "",
        "which side the material fills: +1 or -1, {p: side*(n.p - x_e) > 0}", 1),
    Var("integrator", "Integer", "parameter", "", "0 = classic RK4, 1 = semi-implicit Euler", 0),
    Var("env_no_pull", "Boolean", "parameter", "",
        "clamp the eq. 34 force at >= 0 (a surface cannot pull)", True),
)

UNITS: dict[str, dict[str, int]] = {
    "rad": {"rad": 1}, "rad/s": {"rad": 1, "s": -1}, "rad/s2": {"rad": 1, "s": -2},
    "N.m": {"kg": 1, "m": 2, "s": -2}, "N": {"kg": 1, "m": 1, "s": -2}, "m": {"m": 1},
    "m/s": {"m": 1, "s": -1}, "m/s2": {"m": 1, "s": -2}, "N/m": {"kg": 1, "s": -2},
    "N.s/m": {"kg": 1, "s": -1}, "N.m.s/rad": {"kg": 1, "m": 2, "s": -1, "rad": -1},
    "kg": {"kg": 1}, "s": {"s": 1}, "J": {"kg": 1, "m": 2, "s": -2}, "1": {},
}


def value_references() -> dict[str, tuple[str, int]]:
    """name -> (type, value reference); value references count per type from 0."""
    counters = {"Real": 0, "Integer": 0, "Boolean": 0}
    out: dict[str, tuple[str, int]] = {}
    for v in VARIABLES:
        out[v.name] = (v.type, counters[v.type])
        counters[v.type] += 1
    return out


def _cfloat(x: float) -> str:
    if np.isnan(x):
        return "NAN"
    return repr(float(x))


def _arr(values: np.ndarray | list[float]) -> str:
    return "{" + ", ".join(_cfloat(float(x)) for x in np.ravel(values)) + "}"


def generate_header(arm: ArmModel, guid: str) -> str:
    """The C++ header the FMU source includes: model numbers + variable table."""
    m = arm.model
    lines = [
        "// GENERATED by plant_fmu/build.py from hil/models/puma560_paper.urdf. Do not edit.",
        "#pragma once",
        f'#define MODEL_GUID "{{{guid}}}"',
        "struct JointSpec { const char* name; int parent; double R[9]; double p[3]; double mass;",
        "                   double com[3]; double I[9]; double armature; };",
        f"static const int ARM_NJ = {N_JOINTS};",
        "static const JointSpec ARM_JOINTS[ARM_NJ] = {",
    ]
    for j in range(1, m.njoints):
        if m.joints[j].shortname() != "JointModelRZ":
            raise FmuError(f"joint {m.names[j]} is {m.joints[j].shortname()}; the FMU source expects "
                           "revolute-z joints (JointModelRZ) only")
        pl = m.jointPlacements[j]
        inertia = m.inertias[j]
        lines.append(
            f'  {{"{m.names[j]}", {m.parents[j]}, {_arr(pl.rotation)}, {_arr(pl.translation)}, '
            f"{_cfloat(inertia.mass)}, {_arr(inertia.lever)}, {_arr(inertia.inertia)}, "
            f"{_cfloat(m.armature[j - 1])}}},"
        )
    lines.append("};")
    tool = m.frames[arm.tool_frame_id]
    if tool.parentJoint != N_JOINTS:
        raise FmuError(f"tool frame hangs on joint {tool.parentJoint}, expected joint {N_JOINTS}")
    lines += [
        f"static const double ARM_TOOL_R[9] = {_arr(tool.placement.rotation)};",
        f"static const double ARM_TOOL_P[3] = {_arr(tool.placement.translation)};",
    ]
    vrs = value_references()
    by_type: dict[str, list[Var]] = {"Real": [], "Integer": [], "Boolean": []}
    for v in VARIABLES:
        by_type[v.type].append(v)
        lines.append(f"static const unsigned VR_{v.name} = {vrs[v.name][1]}u;")
    reals = by_type["Real"]
    first_param = next(i for i, v in enumerate(reals) if v.causality == "parameter")
    first_output = next(i for i, v in enumerate(reals) if v.causality == "output")
    if any(v.causality != "input" for v in reals[:first_param]) or any(
        v.causality != "parameter" for v in reals[first_param:first_output]
    ) or any(v.causality != "output" for v in reals[first_output:]):
        raise FmuError("VARIABLES must list Real inputs, then parameters, then outputs")
    lines += [
        f"static const int N_REAL = {len(reals)};",
        f"static const int N_INTEGER = {len(by_type['Integer'])};",
        f"static const int N_BOOLEAN = {len(by_type['Boolean'])};",
        f"static const unsigned VR_INPUT_END = {first_param}u;",
        f"static const unsigned VR_PARAM_BEGIN = {first_param}u;",
        f"static const unsigned VR_PARAM_END = {first_output}u;",
        "static const double REAL_START[N_REAL] = "
        + _arr([float("nan") if v.start is None else float(v.start) for v in reals]) + ";",
        "static const char* const REAL_NAMES[N_REAL] = {"
        + ", ".join(f'"{v.name}"' for v in reals) + "};",
        "static const int INTEGER_START[N_INTEGER] = {"
        + ", ".join(str(int(v.start or 0)) for v in by_type["Integer"]) + "};",
        "static const int BOOLEAN_START[N_BOOLEAN] = {"
        + ", ".join("1" if v.start else "0" for v in by_type["Boolean"]) + "};",
    ]
    return "\n".join(lines) + "\n"


def generate_model_description(guid: str) -> str:
    vrs = value_references()
    out = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        '<fmiModelDescription fmiVersion="2.0" modelName="Puma560Contact"',
        f'  guid="{{{guid}}}"',
        '  description="Puma 560 arm (Hu, Wang, Chen 2020, Table 1) with an eq. 34 spring-damper '
        'surface; Pinocchio ABA dynamics, fixed-step RK4 sub-steps"',
        '  generationTool="hil-iftc plant_fmu/build.py" variableNamingConvention="flat"'
        ' numberOfEventIndicators="0">',
        f'  <CoSimulation modelIdentifier="{MODEL_IDENTIFIER}" canHandleVariableCommunicationStepSize="true"'
        ' canGetAndSetFMUstate="true" canSerializeFMUstate="false" canNotUseMemoryManagementFunctions="true"'
        ' providesDirectionalDerivative="false"/>',
        "  <UnitDefinitions>",
    ]
    for name, base in UNITS.items():
        if base:
            attrs = " ".join(f'{k}="{e}"' for k, e in base.items())
            out.append(f'    <Unit name="{escape(name)}"><BaseUnit {attrs}/></Unit>')
        else:
            out.append(f'    <Unit name="{escape(name)}"/>')
    out += [
        "  </UnitDefinitions>",
        '  <DefaultExperiment startTime="0.0" stopTime="1.0" stepSize="0.001"/>',
        "  <ModelVariables>",
    ]
    index_of: dict[str, int] = {}
    for idx, v in enumerate(VARIABLES, 1):
        index_of[v.name] = idx
        _vtype, vr = vrs[v.name]
        variability = "continuous" if (v.type == "Real" and v.causality != "parameter") else (
            "fixed" if v.causality == "parameter" else "discrete")
        head = (f'    <ScalarVariable name="{v.name}" valueReference="{vr}" causality="{v.causality}" '
                f'variability="{variability}"')
        if v.causality == "parameter":
            head += ' initial="exact"'
        head += f' description="{escape(v.description)}">'
        if v.type == "Real":
            unit = f' unit="{escape(v.unit)}"'
            start = "" if v.start is None else f' start="{float(v.start)!r}"'
            body = f"<Real{unit}{start}/>"
        elif v.type == "Integer":
            body = f'<Integer start="{int(v.start or 0)}"/>'
        else:
            body = f'<Boolean start="{"true" if v.start else "false"}"/>'
        out.append(f"{head}{body}</ScalarVariable>")
    outputs = [v for v in VARIABLES if v.causality == "output"]
    out += ["  </ModelVariables>", "  <ModelStructure>", "    <Outputs>"]
    out += [f'      <Unknown index="{index_of[v.name]}"/>' for v in outputs]
    out += ["    </Outputs>", "    <InitialUnknowns>"]
    out += [f'      <Unknown index="{index_of[v.name]}"/>' for v in outputs]
    out += ["    </InitialUnknowns>", "  </ModelStructure>", "</fmiModelDescription>"]
    return "\n".join(out) + "\n"


def include_dirs() -> list[Path]:
    """Header directories of the installed pin (+ cmeel-eigen, boost) and fmpy wheels."""
    import fmpy
    import pinocchio

    prefix = None
    for parent in Path(pinocchio.__file__).resolve().parents:
        cand = parent / "cmeel.prefix" / "include"
        if (cand / "pinocchio" / "multibody.hpp").is_file():
            prefix = cand
            break
    if prefix is None:
        raise FmuError("Pinocchio C++ headers not found next to the pinocchio package "
                       "(expected site-packages/cmeel.prefix/include/pinocchio): reinstall `pin`")
    eigen = prefix / "eigen3"
    if not (eigen / "Eigen" / "Dense").is_file():
        raise FmuError(f"Eigen headers not found at {eigen}: `pip install cmeel-eigen` "
                       "(it is in tools/constraints.txt)")
    fmi = Path(fmpy.__file__).resolve().parent / "c-code"
    if not (fmi / "fmi2Functions.h").is_file():
        raise FmuError(f"FMI 2 headers not found in {fmi}: reinstall fmpy")
    return [prefix, eigen, fmi]


def _compiler_version() -> str:
    try:
        res = subprocess.run([CXX, "--version"], capture_output=True, text=True, timeout=30, check=True)
    except (OSError, subprocess.SubprocessError) as exc:
        raise FmuError(f"C++ compiler {CXX!r} not usable ({exc}); install g++ (apt-get install g++)") from exc
    return res.stdout.strip().splitlines()[0]


def _sources() -> list[Path]:
    return sorted(p for p in SRC_DIR.iterdir() if p.suffix in {".cpp", ".hpp", ".h"})


@dataclass(frozen=True)
class BuildInputs:
    """Everything that goes into the binary; `key` is the cache key."""

    header: str
    model_description_template: str  # with the placeholder GUID
    key: str


_GUID_PLACEHOLDER = "00000000-0000-0000-0000-000000000000"


def build_inputs(arm: ArmModel | None = None, *, extra_flags: tuple[str, ...] = ()) -> BuildInputs:
    """Compute the generated files and the cache key (cheap, no compile)."""
    import pinocchio

    arm = arm if arm is not None else load_arm()
    header = generate_header(arm, _GUID_PLACEHOLDER)
    md = generate_model_description(_GUID_PLACEHOLDER)
    h = hashlib.sha256()
    for part in (
        *(p.name.encode() + b"\0" + p.read_bytes() for p in _sources()),
        header.encode(),
        md.encode(),
        Path(__file__).read_bytes(),
        " ".join((*CXX_FLAGS, *LINK_FLAGS, *extra_flags)).encode(),
        _compiler_version().encode(),
        str(pinocchio.__version__).encode(),
    ):
        h.update(hashlib.sha256(part).digest())
    return BuildInputs(header=header, model_description_template=md, key=h.hexdigest())


@contextmanager
def _lock(out_dir: Path) -> Iterator[None]:
    # Several test sessions may ask for the FMU at once: one compiles, the others wait.
    out_dir.mkdir(parents=True, exist_ok=True)
    with open(out_dir / ".lock", "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def fmu_path(out_dir: Path = DEFAULT_OUT_DIR) -> Path:
    return out_dir / f"{MODEL_IDENTIFIER}.fmu"


def cached_key(out_dir: Path = DEFAULT_OUT_DIR) -> str | None:
    key_file = out_dir / f"{MODEL_IDENTIFIER}.key"
    if key_file.is_file() and fmu_path(out_dir).is_file():
        return key_file.read_text().strip()
    return None


def ensure_built(out_dir: Path = DEFAULT_OUT_DIR, *, force: bool = False,
                 progress: Callable[[str], None] | None = None) -> Path:
    """Return the FMU path, compiling only when the cache key changed (or `force`)."""
    say = progress or log.info
    inputs = build_inputs()
    with _lock(out_dir):
        if not force and cached_key(out_dir) == inputs.key:
            say(f"FMU up to date: {fmu_path(out_dir)} (key {inputs.key[:12]})")
            return fmu_path(out_dir)
        return _build(out_dir, inputs, say)


def _build(out_dir: Path, inputs: BuildInputs, say: Callable[[str], None]) -> Path:
    global compile_calls
    guid = str(uuid.UUID(inputs.key[:32]))
    header = inputs.header.replace(_GUID_PLACEHOLDER, guid)
    md = inputs.model_description_template.replace(_GUID_PLACEHOLDER, guid)
    work = out_dir / "work"
    if work.exists():
        shutil.rmtree(work)
    (work / "gen").mkdir(parents=True)
    (work / "gen" / "puma560_model.hpp").write_text(header)
    so = work / f"{MODEL_IDENTIFIER}.so"
    cmd = [CXX, *CXX_FLAGS, f"-I{work / 'gen'}", *(f"-I{d}" for d in include_dirs()),
           *(str(p) for p in _sources() if p.suffix == ".cpp"), "-o", str(so), *LINK_FLAGS]
    say(f"compiling the FMU binary (key {inputs.key[:12]}); this takes about half a minute ...")
    log.debug("compile command: %s", " ".join(cmd))
    compile_calls += 1
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    while True:
        try:
            output, _ = proc.communicate(timeout=15)
            break
        except subprocess.TimeoutExpired:
            say(f"  ... still compiling ({time.monotonic() - t0:.0f} s)")
    if proc.returncode != 0:
        raise FmuError(f"FMU compile failed (exit {proc.returncode}):\n{output[-4000:]}\n"
                       f"command: {' '.join(cmd)}")
    say(f"compiled in {time.monotonic() - t0:.0f} s; packaging")
    tmp_fd, tmp_name = tempfile.mkstemp(dir=out_dir, suffix=".fmu.tmp")
    os.close(tmp_fd)
    with zipfile.ZipFile(tmp_name, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("modelDescription.xml", md)
        z.write(so, f"binaries/linux64/{MODEL_IDENTIFIER}.so")
        z.writestr("documentation/index.html", _doc_html())
    os.replace(tmp_name, fmu_path(out_dir))
    (out_dir / f"{MODEL_IDENTIFIER}.key").write_text(inputs.key + "\n")
    say(f"wrote {fmu_path(out_dir)}")
    return fmu_path(out_dir)


def _doc_html() -> str:
    return ("<html><body><h1>Puma560Contact</h1><p>The Puma 560 arm of Hu, Wang, Chen (2020) with a "
            "spring-damper surface (eq. 34). Inputs: tau_1..6 [N.m], env_surface_pos/vel, "
            "env_stiffness, env_damping. See docs/fmu.md in the hil-iftc repository.</p></body></html>")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--force", action="store_true", help="rebuild even if the cache key is unchanged")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT_DIR,
                        help=f"output directory (default {DEFAULT_OUT_DIR.relative_to(REPO)})")


def run(args: argparse.Namespace) -> int:
    def say(msg: str) -> None:
        print(f"[build-fmu] {msg}", file=sys.stderr, flush=True)

    path = ensure_built(args.out, force=args.force, progress=say)
    print(path)
    return 0


if __name__ == "__main__":  # `python -m plant_fmu.build [--force] [--out DIR]`, same as `hil build-fmu`
    _parser = argparse.ArgumentParser(prog="python -m plant_fmu.build",
                                      description="build the arm + contact FMU (cached by a hash of its inputs)")
    add_arguments(_parser)
    sys.exit(run(_parser.parse_args()))
