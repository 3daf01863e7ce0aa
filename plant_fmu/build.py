"""Compile the plant FMU (FMI 2.0 Co-Simulation) and cache it by a hash of its sources.

``modelDescription.xml`` is generated from the variable table in ``model.h``
(the one source of truth for names, value references, causalities, start
values and units); the C sources are compiled with the system C compiler
against the FMI headers shipped in the fmpy wheel and zipped, together with
``sources/``, into ``NmpcArm.fmu``.
"""

from __future__ import annotations

import hashlib
import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import uuid
import zipfile
from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import quoteattr

from nmpc import NmpcError, __version__
from nmpc.data.artefact import file_mode

__all__ = [
    "FMU_NAME",
    "MODEL_IDENTIFIER",
    "BuildError",
    "Variable",
    "build_fmu",
    "cache_dir",
    "ensure_fmu",
    "model_description_xml",
    "source_hash",
    "variables",
]

MODEL_IDENTIFIER = "NmpcArm"
FMU_NAME = f"{MODEL_IDENTIFIER}.fmu"
_HERE = Path(__file__).resolve().parent
_SOURCES = ("model.h", "model.c", "fmi2.c")
_C_FILES = ("model.c", "fmi2.c")
_CFLAGS = ("-O3", "-std=c99", "-fPIC", "-fno-math-errno", "-Wall", "-Wextra")
_LDFLAGS = ("-shared", "-lm")
_VAR_RE = re.compile(
    r'^\s*X\((\w+),\s*(\d+),\s*(\w+),\s*(\w+),\s*([-+0-9.eE]+),\s*"([^"]*)",\s*"([^"]*)"\)'
)


class BuildError(NmpcError):
    """The FMU cannot be built (no C compiler, compile error, unsupported platform)."""


@dataclass(frozen=True)
class Variable:
    """One FMU variable as declared in ``model.h``."""

    name: str
    vr: int
    causality: str
    variability: str
    start: float
    unit: str
    description: str


def variables() -> list[Variable]:
    """The FMU's variables, parsed from the ``NMPC_VARIABLES`` table in ``model.h``."""
    out = []
    for line in (_HERE / "model.h").read_text().splitlines():
        m = _VAR_RE.match(line)
        if m:
            name, vr, caus, var, start, unit, desc = m.groups()
            out.append(Variable(name, int(vr), caus, var, float(start), unit, desc))
    if [v.vr for v in out] != list(range(len(out))):
        raise BuildError("model.h: value references must be 0..N-1 in table order")
    return out


def _platform() -> tuple[str, str]:
    """(FMI platform folder, shared-library suffix) of this machine."""
    system, machine = sys.platform, platform.machine().lower()
    bits = "64" if sys.maxsize > 2**32 else "32"
    if machine not in ("x86_64", "amd64", "i386", "i686", "x86", "aarch64", "arm64"):
        raise BuildError(f"unsupported machine {machine!r} for an FMI 2.0 binary")
    if system.startswith("linux"):
        return f"linux{bits}", ".so"
    if system == "darwin":
        return f"darwin{bits}", ".dylib"
    if system in ("win32", "cygwin"):
        return f"win{bits}", ".dll"
    raise BuildError(f"unsupported platform {system!r} for an FMI 2.0 binary")


def _fmi_headers() -> Path:
    try:
        import fmpy
    except ImportError:  # pragma: no cover - fmpy is a dependency
        raise BuildError("fmpy is not installed; it provides the FMI headers") from None
    inc = Path(fmpy.__file__).resolve().parent / "c-code"
    if not (inc / "fmi2Functions.h").is_file():
        raise BuildError(f"FMI 2.0 headers not found in {inc}")
    return inc


def _compiler() -> str:
    cc = os.environ.get("CC")
    cands = [cc] if cc else ["cc", "gcc", "clang"]
    for c in cands:
        path = shutil.which(c)
        if path:
            return path
    raise BuildError("no C compiler found (tried " + ", ".join(cands) + "); install gcc or set $CC")


def source_hash() -> str:
    """sha256 over the C sources, this build script, the build flags and the platform."""
    h = hashlib.sha256()
    for name in (*_SOURCES, "build.py"):
        h.update(name.encode())
        h.update((_HERE / name).read_bytes())
    h.update(" ".join(_CFLAGS + _LDFLAGS).encode())
    h.update("/".join(_platform()).encode())
    return h.hexdigest()


def cache_dir() -> Path:
    """``$NMPC_CACHE_DIR/fmu/<hash>/`` or ``~/.cache/nmpc-arm/fmu/<hash>/``."""
    root = os.environ.get("NMPC_CACHE_DIR")
    base = Path(root) / "fmu" if root else Path.home() / ".cache" / "nmpc-arm" / "fmu"
    return base / source_hash()[:16]


def _fmt(x: float) -> str:
    return repr(float(x))


def model_description_xml(guid: str) -> str:
    """The ``modelDescription.xml`` text for the variables in ``model.h``."""
    vs = variables()
    units = sorted({v.unit for v in vs if v.unit})
    lines = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        "<fmiModelDescription",
        '  fmiVersion="2.0"',
        f'  modelName="{MODEL_IDENTIFIER}"',
        f'  guid="{{{guid}}}"',
        '  description="4-DOF redundant arm with four geared DC motors (nmpc-arm plant)"',
        f'  generationTool="nmpc-arm {__version__}"',
        '  variableNamingConvention="structured"',
        '  numberOfEventIndicators="0">',
        "  <CoSimulation",
        f'    modelIdentifier="{MODEL_IDENTIFIER}"',
        '    canHandleVariableCommunicationStepSize="true"',
        '    canGetAndSetFMUstate="true"',
        '    canSerializeFMUstate="true"',
        '    canNotUseMemoryManagementFunctions="false">',
        "    <SourceFiles>",
        *[f'      <File name="{f}"/>' for f in _C_FILES],
        "    </SourceFiles>",
        "  </CoSimulation>",
        "  <UnitDefinitions>",
        *[f"    <Unit name={quoteattr(u)}/>" for u in units],
        "  </UnitDefinitions>",
        '  <DefaultExperiment startTime="0" stopTime="10" stepSize="0.01"/>',
        "  <ModelVariables>",
    ]
    for v in vs:
        start = "" if v.causality == "output" else f' start="{_fmt(v.start)}"'
        unit = f" unit={quoteattr(v.unit)}" if v.unit else ""
        lines.append(
            f'    <ScalarVariable name={quoteattr(v.name)} valueReference="{v.vr}"'
            f' causality="{v.causality}" variability="{v.variability}"'
            f" description={quoteattr(v.description)}>"
        )
        lines.append(f"      <Real{unit}{start}/>")
        lines.append("    </ScalarVariable>")
    outputs = [i + 1 for i, v in enumerate(vs) if v.causality == "output"]
    lines += [
        "  </ModelVariables>",
        "  <ModelStructure>",
        "    <Outputs>",
        *[f'      <Unknown index="{i}"/>' for i in outputs],
        "    </Outputs>",
        "    <InitialUnknowns>",
        *[f'      <Unknown index="{i}"/>' for i in outputs],
        "    </InitialUnknowns>",
        "  </ModelStructure>",
        "</fmiModelDescription>",
        "",
    ]
    return "\n".join(lines)


def _compile(work: Path, plat: str, suffix: str) -> Path:
    cc = _compiler()
    lib = work / "binaries" / plat / f"{MODEL_IDENTIFIER}{suffix}"
    lib.parent.mkdir(parents=True)
    cmd = [
        cc,
        *_CFLAGS,
        f"-I{_fmi_headers()}",
        f"-I{_HERE}",
        *[str(_HERE / f) for f in _C_FILES],
        "-o",
        str(lib),
        *_LDFLAGS,
    ]
    try:
        res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    except OSError as err:
        raise BuildError(f"cannot run the C compiler {cc}: {err.strerror}") from None
    if res.returncode != 0:
        first = (res.stderr or res.stdout).strip().splitlines()
        raise BuildError(f"compiling the FMU failed: {first[0] if first else 'unknown error'}")
    return lib


def _write_fmu(dest: Path, digest: str) -> None:
    """Build the .fmu into a temporary file next to ``dest`` and rename it onto ``dest``."""
    plat, suffix = _platform()
    guid = str(uuid.UUID(digest[:32]))
    dest.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="nmpc-fmu-") as tmp:
        work = Path(tmp)
        lib = _compile(work, plat, suffix)
        fd, tmp_fmu = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=".tmp", dir=dest.parent)
        os.close(fd)
        os.chmod(tmp_fmu, file_mode())  # mkstemp's 0600 would hide the FMU from other users
        try:
            with zipfile.ZipFile(tmp_fmu, "w", zipfile.ZIP_DEFLATED) as zf:
                zf.writestr("modelDescription.xml", model_description_xml(guid))
                zf.write(lib, f"binaries/{plat}/{lib.name}")
                for name in _SOURCES:
                    zf.write(_HERE / name, f"sources/{name}")
            os.replace(tmp_fmu, dest)
        except BaseException:
            Path(tmp_fmu).unlink(missing_ok=True)
            raise


def build_fmu(out_dir: str | Path | None = None, force: bool = False) -> Path:
    """Build ``NmpcArm.fmu`` and return its path.

    ``out_dir`` None builds into the cache (:func:`cache_dir`; an existing cached
    FMU is reused unless ``force``). With ``out_dir`` the FMU is written there and
    an existing file is refused unless ``force``. Raises :class:`BuildError`
    (an :class:`NmpcError`) if no C compiler is found or compilation fails.
    """
    digest = source_hash()
    if out_dir is None:
        dest = cache_dir() / FMU_NAME
        if dest.is_file() and not force:
            return dest
    else:
        from nmpc.data.artefact import check_output

        dest = check_output(Path(out_dir) / FMU_NAME, force, kind="file")
    _write_fmu(dest, digest)
    return dest


def ensure_fmu() -> Path:
    """Path of the cached FMU for the current sources, building it on first use."""
    return build_fmu(None, force=False)
