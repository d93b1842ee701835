"""Command-line arguments every command shares: number types, the face options, range checks.

Every face command picks its face with the same options (:func:`add_face_arguments`,
:func:`face_spec`): ``--level N`` for the bundled generic face at Loop level N, or
``--mesh FILE --landmarks FILE [--units m|cm|mm]`` for an imported one.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from facejax.config.choices import DEFAULT_LEVEL, IMAGE_PX, MAX_LEVEL, MIN_LEVEL, UNITS
from facejax.errors import FacejaxError


class Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line (``facejax CMD: error: ...``, exit 2); the
    usage is shown by ``--help``."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


# ----------------------------------------------------------------------------- argparse types


def number_arg(name):
    """An argparse type for a finite float (range checks come later, as one-line errors)."""
    def parse(text):
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text!r}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{name} must be a finite number, got {text!r}")
        return value
    return parse


def positive_number(name):
    """An argparse type for a finite float > 0."""
    base = number_arg(name)

    def parse(text):
        value = base(text)
        if value <= 0:
            raise argparse.ArgumentTypeError(f"{name} must be positive, got {text!r}")
        return value
    return parse


def integer_arg(name):
    """An argparse type for an integer (range checks come later, as one-line errors)."""
    def parse(text):
        try:
            return int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got {text!r}") from None
    return parse


def positive_integer(name):
    """An argparse type for an integer > 0."""
    base = integer_arg(name)

    def parse(text):
        value = base(text)
        if value <= 0:
            raise argparse.ArgumentTypeError(f"{name} must be a positive integer, got {text!r}")
        return value
    return parse


def check_image_px(option: str, value: int, what: str = "pixels") -> None:
    """Refuse a frame side outside :data:`~facejax.config.choices.IMAGE_PX`."""
    lo, hi = IMAGE_PX
    if not lo <= value <= hi:
        raise FacejaxError(f"{option} must be in {lo}-{hi} {what}, got {value}")


# ----------------------------------------------------------------------------- face options


def add_face_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the face-selection options every face command shares."""
    g = parser.add_argument_group(
        "face", "the bundled generic face (--level), or an imported one (--mesh with --landmarks)")
    g.add_argument("--level", type=integer_arg("--level"), metavar="N",
                   help=f"Loop-subdivision level of the generic face, {MIN_LEVEL}-{MAX_LEVEL} "
                        f"(default {DEFAULT_LEVEL}; 0 ~1.1k, 1 ~4.4k, 2 ~17k, 3 ~69k vertices)")
    g.add_argument("--mesh", metavar="FILE",
                   help="import a face mesh (OBJ, PLY, STL, GLB, glTF, OFF); needs --landmarks")
    g.add_argument("--landmarks", metavar="FILE",
                   help="landmark JSON for --mesh: landmark name or iBUG index -> vertex index")
    g.add_argument("--units", metavar="UNIT",
                   help="length unit of --mesh: m, cm or mm (default m; a face whose size reads "
                        "as cm or mm is refused with a hint)")


def face_spec(args: argparse.Namespace, default_level: int = DEFAULT_LEVEL) -> dict:
    """Validate the face options; return ``{"level": N}`` or ``{"mesh", "landmarks", "units"}``
    (paths made absolute), the spec :func:`facejax.face.build.build` reads."""
    mesh, landmarks = getattr(args, "mesh", None), getattr(args, "landmarks", None)
    level, units = getattr(args, "level", None), getattr(args, "units", None)
    if mesh is None and landmarks is None:
        if units is not None:
            raise FacejaxError("--units applies to an imported face: give it with --mesh")
        level = default_level if level is None else level
        if not MIN_LEVEL <= level <= MAX_LEVEL:
            raise FacejaxError(
                f"--level must be in {MIN_LEVEL}-{MAX_LEVEL} (Loop level of the generic face), "
                f"got {level}")
        return {"level": int(level)}
    if mesh is None or landmarks is None:
        given, missing = ("--mesh", "--landmarks") if mesh is not None else ("--landmarks",
                                                                             "--mesh")
        raise FacejaxError(f"{given} needs {missing}: an imported face is given by both")
    if level is not None:
        raise FacejaxError("--level selects the generic face; it cannot be combined with --mesh")
    if units is not None and units not in UNITS:
        raise FacejaxError(f"--units must be one of {', '.join(UNITS)}, got {units!r}")
    for opt, p in (("--mesh", mesh), ("--landmarks", landmarks)):
        if not Path(p).is_file():
            what = "is not a file" if Path(p).exists() else "does not exist"
            raise FacejaxError(f"{opt} {p} {what}")
    return {"mesh": str(Path(mesh).resolve()), "landmarks": str(Path(landmarks).resolve()),
            "units": units}


def retarget_spec(args) -> dict | None:
    """The face of ``--retarget`` as a face spec (``{"level"}`` or ``{"mesh", "landmarks",
    "units"}``), or None without it; a bad value is a :class:`FacejaxError` naming the option."""
    face = getattr(args, "retarget", None)
    landmarks = getattr(args, "retarget_landmarks", None)
    units = getattr(args, "retarget_units", None)
    if face is None:
        if landmarks is not None or units is not None:
            raise FacejaxError("--retarget-landmarks and --retarget-units apply to an imported "
                               "face: give it with --retarget MESH")
        return None
    if face.strip().lstrip("-").isdigit():
        level = int(face)
        if not MIN_LEVEL <= level <= MAX_LEVEL:
            raise FacejaxError(f"--retarget {face}: a generic-face level must be in "
                               f"{MIN_LEVEL}-{MAX_LEVEL}")
        if landmarks is not None or units is not None:
            raise FacejaxError(f"--retarget {face} is a generic-face level: "
                               "--retarget-landmarks and --retarget-units apply to a mesh")
        return {"level": level}
    mesh = Path(face)
    if not mesh.is_file():
        raise FacejaxError(f"--retarget {face}: expected a generic-face level "
                           f"({MIN_LEVEL}-{MAX_LEVEL}) or a mesh file, and no such file exists")
    if landmarks is None:
        raise FacejaxError(f"--retarget {face} needs --retarget-landmarks FILE (its landmark "
                           "JSON)")
    if not Path(landmarks).is_file():
        raise FacejaxError(f"--retarget-landmarks {landmarks}: no such file")
    if units is not None and units not in UNITS:
        raise FacejaxError(f"--retarget-units must be one of {', '.join(UNITS)}, got {units!r}")
    return {"mesh": str(mesh.resolve()), "landmarks": str(Path(landmarks).resolve()),
            "units": units}


def out_path(text: str) -> str:
    """An argparse type for ``--out``: a non-empty path (an empty one would mean the current
    folder)."""
    if not text.strip():
        raise argparse.ArgumentTypeError("--out must be a path, got an empty one")
    return text
