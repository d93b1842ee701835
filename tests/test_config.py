"""The typed config schema (facejax.config) and `facejax config show/validate`."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
import textwrap
import tomllib
import typing
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import facejax.config as C
import facejax.config.fields as F
from facejax.app.cli import main
from facejax.errors import FacejaxError

ROOT = Path(__file__).resolve().parents[1]
CONFIG_FILES = sorted((ROOT / "configs").glob("*.toml")) + sorted(
    (ROOT / "configs").glob("*.y*ml"))


def write(tmp_path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


# ----------------------------------------------------------------------------- defaults = code


def test_defaults_match_the_code():
    """The schema's defaults are the library's: each object read from a default section equals
    the object's own defaults."""
    from facejax.face.build import MuscleParams
    from facejax.face.integrate import EquilibriumSolver, ImplicitEuler
    from facejax.face.simulation import integrator_from_config, make_integrator
    from facejax.fit.frame import SOLVERS, FitSettings
    from facejax.mesh import DEFAULT_LEVEL
    from facejax.render import camera as cam
    from facejax.tissue.lattice import TissueParams
    from facejax.transducer.compare import CompareSettings
    from facejax.vision.points import DEFAULT_SKIN_POINTS
    from facejax.vision.track import TrackerSettings

    cfg = C.Config()
    assert TissueParams.from_config(cfg.tissue) == TissueParams()
    assert MuscleParams.from_config(cfg.muscles) == MuscleParams()
    assert DEFAULT_LEVEL == cfg.face.level
    assert cfg.face.spec() == {"level": DEFAULT_LEVEL}
    assert tuple(SOLVERS) == C.FIT_SOLVERS
    integ = integrator_from_config(cfg.integrator, None, cfg.video.fps)  # implicit: no model
    assert integ == make_integrator(None, "implicit", cfg.video.fps)
    assert type(integ[0]) is ImplicitEuler and integ[1] == 1
    split = integrator_from_config(dataclasses.replace(cfg.integrator, substeps=4), None, 30.0)
    assert split[0].dt == pytest.approx(1 / 120) and split[1] == 4
    assert EquilibriumSolver.from_config(cfg.integrator) == EquilibriumSolver()
    assert TrackerSettings.from_config(cfg.tracking) == TrackerSettings()
    assert cfg.tracking.extra_points == DEFAULT_SKIN_POINTS
    assert CompareSettings.from_config(cfg.compare) == CompareSettings()
    assert FitSettings.from_config(cfg.fit) == FitSettings()
    # The camera section's defaults are frontal_camera's.
    a, b = cam.camera_from_config(cfg.camera), cam.frontal_camera(cfg.camera.width,
                                                                  cfg.camera.height)
    for k in ("fx", "fy", "cx", "cy", "R", "t"):
        assert float(abs(getattr(a, k) - getattr(b, k)).max()) == 0.0, k
    # Demo options: --fps, --duration, --size.
    from facejax.app.cli import build_parser

    demo = build_parser().parse_args(["demo"])
    assert (demo.fps, demo.duration) == (cfg.video.fps, cfg.video.duration)
    assert demo.size == cfg.camera.width == cfg.camera.height


def test_facejax_neck_reads_the_shared_schema():
    from facejax.app.commands import neck as neck_cli

    fields = {f.name: f.default for f in dataclasses.fields(C.NeckConfig)}
    assert neck_cli.load_config(None) == fields
    paths = sorted((ROOT / "configs").glob("neck_*.toml"))
    assert len(paths) >= 2
    for path in paths:
        cfg = C.load_config(path)
        assert cfg.neck.as_dict() == neck_cli.load_config(str(path)), path
        assert cfg.experiment.command in ("neck_simulate", "neck_fit"), path


def test_optional_keys_default_to_none_and_every_key_is_documented():
    for cls in C.SECTIONS.values():
        assert cls.doc(), cls
        for f, tp in F._fields(cls):
            assert f.metadata["doc"], f"{cls.SECTION}.{f.name}"
            if type(None) in typing.get_args(tp):
                assert f.default is None, f"{cls.SECTION}.{f.name}: an unset key must default " \
                                          "to None (TOML cannot write null)"


def test_module_docstring_is_the_reference():
    ref = C.dump_toml(C.Config(), comments=True)
    doc = textwrap.dedent(C.__doc__.split("default)::\n", 1)[1])
    assert doc.strip() == ref.strip(), (
        "regenerate the reference in facejax/config/__init__.py's docstring from "
        "`facejax config show`")


def test_no_jax_import():
    code = ("import sys; import facejax.config, facejax.app.commands.config; "
            "from facejax.app.cli import main; main(['config', 'show', '--plain']); "
            "assert not [m for m in sys.modules if m == 'jax' or m.startswith('jax.')]")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr


# ----------------------------------------------------------------------------- typed errors


@pytest.mark.parametrize(("data", "message"), [
    ({"fit": {"solver": "adam"}},
     "cfg.toml:fit.solver: expected one of box_gauss_newton, levenberg_marquardt, gauss_newton, "
     "bfgs, lbfgsb, projected_gradient, got 'adam'"),
    ({"fit": {"slover": "bfgs"}}, "cfg.toml:fit.slover: expected a key of [fit] ("),
    ({"fitt": {}}, "cfg.toml:fitt: expected a section (experiment, face, "),
    ({"fit": 3}, "cfg.toml:fit: expected a table of [fit] keys, got 3"),
    ({"fit": {"max_steps": 2.5}}, "cfg.toml:fit.max_steps: expected an integer in [1, "),
    ({"fit": {"max_steps": True}}, "cfg.toml:fit.max_steps: expected an integer in [1, "),
    ({"fit": {"tol": True}}, "cfg.toml:fit.tol: expected a number > 0, got True"),
    ({"fit": {"tol": "1e-6"}}, "cfg.toml:fit.tol: expected a number > 0, got '1e-6'"),
    ({"fit": {"tol": -1}}, "cfg.toml:fit.tol: expected a number > 0, got -1"),
    ({"fit": {"tol": float("nan")}}, "cfg.toml:fit.tol: expected a finite number > 0, got nan"),
    ({"fit": {"l2_weight": float("inf")}}, "cfg.toml:fit.l2_weight: expected a finite number"),
    ({"fit": {"l2_weight": 10**400}}, "cfg.toml:fit.l2_weight: expected a finite number >= 0, "
                                      "got an integer of 1329 bits"),
    ({"fit": {"warm_start": 1}}, "cfg.toml:fit.warm_start: expected true or false, got 1"),
    ({"fit": {"level": 7}}, "cfg.toml:fit.level: expected an integer in [0, 3], got 7"),
    ({"fit": {"level": "None"}}, "cfg.toml:fit.level: expected an integer in [0, 3], got 'None'"),
    ({"integrator": {"cg_rtol": 1.0}}, "cfg.toml:integrator.cg_rtol: expected a number in "
                                       "(0, 1), got 1.0"),
    ({"integrator": {"kind": "rk4"}}, "cfg.toml:integrator.kind: expected one of explicit, "
                                      "implicit, reduced, got 'rk4'"),
    ({"neck": {"dt": 0.1}}, "cfg.toml:neck.dt: expected a number in (0, 0.01], got 0.1"),
    ({"neck": {"target": [1, 2]}}, "cfg.toml:neck.target: expected a list of 3 numbers, got "
                                   "[1, 2]"),
    ({"neck": {"target": [1, "2", 3]}}, "cfg.toml:neck.target: expected a list of 3 numbers"),
    ({"neck": {"tone": 1}}, "cfg.toml:neck.tone: expected a number in [0, 1), got 1"),
    ({"tissue": {"layer_modulus": [1, -2, 3]}},
     "cfg.toml:tissue.layer_modulus: expected a list of 3 numbers > 0, got [1, -2, 3]"),
    ({"tissue": {"layer_fractions": [0.7, 0.2]}},
     "cfg.toml:tissue.layer_fractions: expected 2 increasing fractions in (0, 1), got (0.7, "),
    ({"transducer": {"hidden": [64, 0]}},
     "cfg.toml:transducer.hidden: expected a list of integers in [1, 65536], got [64, 0]"),
    ({"transducer": {"hidden": 64}}, "cfg.toml:transducer.hidden: expected a list of integers"),
    ({"transducer": {"validation_fraction": 0}},
     "cfg.toml:transducer.validation_fraction: expected a number in (0, 1), got 0"),
    ({"transducer": {"seed": -1}}, "cfg.toml:transducer.seed: expected an integer in [0, "),
    ({"output": {"meshes": ["obj", "fbx"]}},
     "cfg.toml:output.meshes: expected a list of values (one of obj, glb, ply), got"),
    ({"face": {"mesh": "face.obj"}},
     "cfg.toml:face.landmarks: expected a landmark file when face.mesh is given, got None"),
    ({"face": {"units": "cm"}}, "cfg.toml:face.units: expected no units without face.mesh"),
    ({"face": {"mesh": ""}}, "cfg.toml:face.mesh: expected a file path (non-empty text), got ''"),
    ({"experiment": {"description": "a\nb"}},
     "cfg.toml:experiment.description: expected a one-line string, got 'a\\nb'"),
    ({"experiment": {"expression": "smile"}},
     "cfg.toml:experiment.expression: expected one of neutral, happiness, "),
    ({"experiment": {"expression": "fear", "timeline": "t.toml"}},
     "cfg.toml:experiment.timeline: expected no timeline when experiment.expression is given"),
    ({"video": {"fps": 0}}, "cfg.toml:video.fps: expected a number in (0, 1000], got 0"),
    ({"video": {"duration": 0.01}}, "cfg.toml:video.duration: expected at least one frame"),
    ({"video": {"fourcc": "h264x"}}, "cfg.toml:video.fourcc: expected a 4-character codec"),
    ({"camera": {"elevation_deg": 90}}, "cfg.toml:camera.elevation_deg: expected a number in "
                                        "(-89.9, 89.9), got 90"),
    ({"tracking": {"init": "facemark"}},
     "cfg.toml:tracking.landmark_model: expected a Facemark model file when tracking.init"),
    ({"fit": {1: 2}}, "cfg.toml:fit.1: expected a key of [fit] ("),
    ([1, 2], "cfg.toml: expected a table of sections, got [1, 2]"),
])
def test_bad_values_are_named(data, message):
    with pytest.raises(FacejaxError) as info:
        C.config_from_dict(data, "cfg.toml")
    msg = str(info.value)
    assert msg.startswith(message), msg
    assert "\n" not in msg


def test_ints_are_floats_and_lists_are_tuples():
    cfg = C.config_from_dict({"fit": {"tol": 1}, "neck": {"target": [8, 0, 10]}})
    assert cfg.fit.tol == 1.0 and type(cfg.fit.tol) is float
    assert cfg.neck.target == (8.0, 0.0, 10.0) and all(type(v) is float for v in cfg.neck.target)
    assert isinstance(cfg.transducer.hidden, tuple)
    hash(cfg)  # frozen and hashable


def test_sections_validate_on_construction():
    with pytest.raises(C.ConfigError, match=r"^fit\.solver: expected one of"):
        dataclasses.replace(C.Config().fit, solver="adam")
    with pytest.raises(dataclasses.FrozenInstanceError):
        C.Config().fit.solver = "bfgs"
    with pytest.raises(FacejaxError, match=r"^fit: expected a FitConfig"):
        C.Config(fit={"solver": "bfgs"})


def test_suggestions():
    with pytest.raises(FacejaxError, match=r"did you mean 'solver'\?"):
        C.config_from_dict({"fit": {"slover": "bfgs"}})
    with pytest.raises(FacejaxError, match=r"did you mean 'tracking'\?"):
        C.config_from_dict({"traking": {}})


# ----------------------------------------------------------------------------- hypothesis

_FIELD_NAMES = sorted({f.name for cls in C.SECTIONS.values() for f, _ in F._fields(cls)})
_CHOICES = sorted({a for cls in C.SECTIONS.values() for _, tp in F._fields(cls)
                   for t in [F._unwrap_optional(tp)[0]]
                   if typing.get_origin(t) is typing.Literal for a in typing.get_args(t)})
_scalars = st.one_of(
    st.none(), st.booleans(),
    st.integers(), st.integers(min_value=-(2**300), max_value=2**300),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=20),
    st.sampled_from(["none", "None", "null", "NULL", "~", "", "nan", "NaN", "inf", "-inf",
                     "true", "False", "0", "1e-3", "[]", "{}"]),
    st.sampled_from(_CHOICES),
    st.sampled_from([0, 1, 2, 3, 0.5, 1e-9, 30, -1, 1e308, -0.0]),
    st.sampled_from([400, 5000]).map(lambda n: 10**n),  # past float range, past str() limit
)
_junk = st.recursive(
    _scalars,
    lambda inner: st.one_of(st.lists(inner, max_size=4), st.tuples(inner, inner, inner),
                            st.dictionaries(st.one_of(st.text(max_size=8), st.integers()),
                                            inner, max_size=3)),
    max_leaves=12)
_keys = st.one_of(st.sampled_from(_FIELD_NAMES), st.text(max_size=10), st.integers(),
                  st.none(), st.booleans())
_section = st.one_of(st.dictionaries(_keys, _junk, max_size=6), _junk)
_config_dicts = st.one_of(
    st.dictionaries(st.one_of(st.sampled_from(list(C.SECTIONS)), _keys), _section, max_size=5),
    _junk)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_config_dicts)
def test_malformed_dicts_only_raise_facejax_errors(data):
    try:
        cfg = C.config_from_dict(data, "fuzz.toml")
    except FacejaxError as err:
        msg = str(err)
        assert msg.startswith("fuzz.toml:") and "\n" not in msg, msg
        assert len(msg) < 1000
    else:
        assert isinstance(cfg, C.Config)
        assert C.config_from_dict(C.config_to_dict(cfg)) == cfg


@settings(max_examples=200, deadline=None)
@given(st.dictionaries(st.one_of(st.sampled_from(
    [f"{s}.{f.name}" for s, cls in C.SECTIONS.items() for f, _ in F._fields(cls)]),
    st.text(max_size=12)), _junk, max_size=4))
def test_malformed_overrides_only_raise_facejax_errors(overrides):
    try:
        C.apply_overrides(C.Config(), overrides, "--set")
    except FacejaxError as err:
        assert str(err).startswith("--set") and "\n" not in str(err)


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=200), st.sampled_from([".toml", ".yaml", ".json"]))
def test_malformed_files_only_raise_facejax_errors(tmp_path_factory, text, suffix):
    p = tmp_path_factory.mktemp("fuzz") / f"c{suffix}"
    p.write_text(text, encoding="utf-8", errors="surrogatepass")
    try:
        C.load_config(p)
    except FacejaxError as err:
        assert "\n" not in str(err)


def _valid(tp, check):
    """A strategy of valid values of config type ``tp`` (within ``check``)."""
    tp, optional = F._unwrap_optional(tp)
    origin = typing.get_origin(tp)
    if origin is typing.Literal:
        s = st.sampled_from(typing.get_args(tp))
    elif origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            s = st.lists(_valid(args[0], check), max_size=4).map(tuple)
        else:
            s = st.tuples(*[_valid(a, check) for a in args])
    elif tp is bool:
        s = st.booleans()
    elif tp is int:
        lo = None if check is None else check.lo
        hi = None if check is None else check.hi
        s = st.integers(min_value=lo, max_value=hi)
    elif tp is float:
        kw = {}
        if check is not None:
            kw = {"min_value": check.lo, "max_value": check.hi,
                  "exclude_min": check.lo is not None and not check.lo_closed,
                  "exclude_max": check.hi is not None and not check.hi_closed}
        s = st.floats(allow_nan=False, allow_infinity=False, **kw)
    else:
        s = st.text(alphabet=st.characters(min_codepoint=32, max_codepoint=0x2FFFF,
                                           blacklist_categories=("Cs", "Cc")),
                    min_size=1, max_size=12)
    return st.one_of(st.none(), s) if optional else s


_fields_flat = [(s, f, tp) for s, cls in C.SECTIONS.items() for f, tp in F._fields(cls)]


@st.composite
def _valid_configs(draw):
    picks = draw(st.lists(st.sampled_from(_fields_flat), max_size=8,
                          unique_by=lambda t: (t[0], t[1].name)))
    data: dict = {}
    for s, f, tp in picks:
        data.setdefault(s, {})[f.name] = draw(_valid(tp, f.metadata["check"]))
    try:
        return C.config_from_dict(data)
    except C.ConfigError:  # a check across keys (e.g. face.mesh without face.landmarks)
        return C.Config()


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_valid_configs(), st.booleans())
def test_round_trip_through_toml(cfg, comments):
    text = C.dump_toml(cfg, comments=comments)
    assert C.config_from_dict(tomllib.loads(text)) == cfg
    assert C.config_from_dict(json.loads(json.dumps(C.config_to_dict(cfg)))) == cfg


def test_round_trip_file(tmp_path):
    cfg = C.apply_overrides(C.Config(), {
        "fit.solver": "bfgs", "neck.target": [8, 0, 10.5], "experiment.description": 'a "b" \\c',
        "face": {"mesh": "m.obj", "landmarks": "l.json", "units": "mm"},
        "transducer.hidden": [], "tissue.gravity": [0, -1e-300, 5e300]})
    p = tmp_path / "c.toml"
    p.write_text(C.dump_toml(cfg, comments=True))
    assert C.load_config(p) == cfg
    assert C.load_config(p) != C.Config()


# ----------------------------------------------------------------------------- files


@pytest.mark.parametrize("path", CONFIG_FILES, ids=lambda p: p.name)
def test_every_shipped_config_validates(path):
    assert isinstance(C.load_config(path), C.Config)


def test_yaml_and_json(tmp_path):
    y = write(tmp_path, "c.yaml", """\
        fit:
          solver: bfgs
          tol: 1e-4        # YAML 1.1 would read this as a string
          level: null
        neck:
          target: [8, 0, 10]
        """)
    cfg = C.load_config(y)
    assert (cfg.fit.solver, cfg.fit.tol, cfg.fit.level) == ("bfgs", 1e-4, None)
    assert cfg.neck.target == (8.0, 0.0, 10.0)
    assert C.load_config(write(tmp_path, "e.yml", "")) == C.Config()
    j = tmp_path / "c.json"
    j.write_text(json.dumps(C.config_to_dict(cfg)))
    assert C.load_config(j) == cfg
    bad = write(tmp_path, "b.yaml", "fit:\n  solver: adam\n")
    with pytest.raises(FacejaxError, match=r"b\.yaml:fit\.solver: expected one of"):
        C.load_config(bad)
    with pytest.raises(FacejaxError, match=r"invalid YAML"):
        C.load_config(write(tmp_path, "i.yaml", "fit: [\n"))


@pytest.mark.parametrize(("name", "text", "message"), [
    ("missing.toml", None, "missing.toml: no such config file"),
    ("c.ini", "", "c.ini: expected a .toml, .yaml, .yml or .json config file"),
    ("bad.toml", "[fit\n", "bad.toml: invalid TOML ("),
    ("dup.toml", "[fit]\ntol = 1\ntol = 2\n", "dup.toml: invalid TOML ("),
    ("top.yaml", "- 1\n- 2\n", "top.yaml: expected a table of sections, got [1, 2]"),
    ("num.toml", "[fit]\ntol = nan\n", "num.toml:fit.tol: expected a finite number > 0"),
])
def test_file_errors(tmp_path, name, text, message):
    p = tmp_path / name
    if text is not None:
        p.write_text(text)
    with pytest.raises(FacejaxError) as info:
        C.load_config(p)
    assert str(info.value).startswith(str(tmp_path / message)), str(info.value)


def test_not_utf8_and_directory(tmp_path):
    p = tmp_path / "b.toml"
    p.write_bytes(b"\xff\xfe[fit]")
    with pytest.raises(FacejaxError, match="is not UTF-8 text"):
        C.load_config(p)
    d = tmp_path / "d.toml"
    d.mkdir()
    with pytest.raises(FacejaxError, match="is not a file"):
        C.load_config(d)


# ----------------------------------------------------------------------------- overrides


def test_overrides():
    cfg = C.load_config(None, {"fit.solver": "bfgs", "neck": {"tone": 0.3},
                               "fit.level": 2})
    assert (cfg.fit.solver, cfg.neck.tone, cfg.fit.level) == ("bfgs", 0.3, 2)
    assert C.apply_overrides(cfg, {"fit.level": None}).fit.level is None
    with pytest.raises(FacejaxError, match=r"^<overrides>:fit\.solver: expected one of"):
        C.load_config(None, {"fit.solver": "adam"})
    with pytest.raises(FacejaxError, match=r"^<overrides>:fit\.a\.b: expected a key of \[fit\]"):
        C.load_config(None, {"fit.a.b": 1})
    with pytest.raises(FacejaxError, match=r"^<overrides>:fitt\.solver: expected a section"):
        C.load_config(None, {"fitt.solver": 1})
    with pytest.raises(FacejaxError, match=r"^x:fit: expected a table of \[fit\] keys, got 3"):
        C.apply_overrides(C.Config(), {"fit": 3}, "x")


@pytest.mark.parametrize(("text", "expected"), [
    ("fit.solver=bfgs", ("fit.solver", "bfgs")),
    ("fit.tol = 1e-4", ("fit.tol", 1e-4)),
    ("fit.max_steps=5", ("fit.max_steps", 5)),
    ("neck.target=[8, 0, 10]", ("neck.target", [8, 0, 10])),
    ("fit.warm_start=false", ("fit.warm_start", False)),
    ("fit.level=none", ("fit.level", None)),
    ('experiment.description="a = b"', ("experiment.description", "a = b")),
    ("experiment.input=clip.mp4", ("experiment.input", "clip.mp4")),
    ("experiment.input=1\nx = 2", ("experiment.input", "1\nx = 2")),
])
def test_parse_override(text, expected):
    assert C.parse_override(text) == expected


def test_parse_override_needs_a_key():
    with pytest.raises(FacejaxError, match="expected KEY=VALUE"):
        C.parse_override("fit.solver")


# ----------------------------------------------------------------------------- CLI


def test_cli_show_defaults(capsys):
    assert main(["config", "show"]) == 0
    out = capsys.readouterr().out
    assert C.config_from_dict(tomllib.loads(out)) == C.Config()
    assert "# Loop level of the generic face" in out
    assert main(["config", "show", "--plain"]) == 0
    plain = capsys.readouterr().out
    assert "#" not in plain and tomllib.loads(plain)["fit"]["solver"] == "box_gauss_newton"


def test_cli_show_file_json_and_set(tmp_path, capsys):
    p = write(tmp_path, "c.toml", """\
        [fit]
        solver = "bfgs"
        """)
    assert main(["config", "show", str(p), "--json", "--set", "fit.max_steps=7",
                 "--set", "neck.target=[1, 2, 3]"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["fit"]["solver"] == "bfgs" and data["fit"]["max_steps"] == 7
    assert data["neck"]["target"] == [1.0, 2.0, 3.0] and data["fit"]["level"] is None
    assert main(["config", "show", str(p)]) == 0
    assert 'solver = "bfgs"' in capsys.readouterr().out


def test_cli_show_errors(tmp_path, capsys):
    p = write(tmp_path, "c.toml", '[fit]\nsolver = "adam"\n')
    assert main(["config", "show", str(p)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (f"facejax config: error: {p}:fit.solver: expected one of box_gauss_newton, "
                   "levenberg_marquardt, gauss_newton, bfgs, lbfgsb, projected_gradient, got "
                   "'adam'")
    assert main(["config", "show", "--set", "neck.dt=1"]) == 2
    assert "--set:neck.dt: expected a number in (0, 0.01], got 1" in capsys.readouterr().err
    assert main(["config", "show", str(tmp_path / "none.toml")]) == 2
    assert "no such config file" in capsys.readouterr().err


def test_cli_validate(tmp_path, capsys):
    good = write(tmp_path, "good.toml", "[neck]\ntone = 0.2\n")
    bad = write(tmp_path, "bad.yaml", "fit:\n  slover: bfgs\n")
    assert main(["config", "validate", str(good)]) == 0
    assert capsys.readouterr().out == f"{good}: ok\n"
    assert main(["config", "validate", str(good), str(bad)]) == 2
    out, err = capsys.readouterr()
    assert out == f"{good}: ok\n"
    assert err.startswith(f"{bad}:fit.slover: expected a key of [fit] (") and err.count("\n") == 1
    assert "did you mean 'solver'?" in err
    assert main(["config", "validate", str(good), "--set", "neck.tone=2"]) == 2
    assert "good.toml --set:neck.tone: expected a number in [0, 1), got 2" in (
        capsys.readouterr().err)
    with pytest.raises(SystemExit) as info:
        main(["config", "validate"])
    assert info.value.code == 2


def test_cli_validates_shipped_configs(capsys):
    assert main(["config", "validate", *map(str, CONFIG_FILES)]) == 0
    out = capsys.readouterr().out
    assert out.count(": ok\n") == len(CONFIG_FILES)


def test_interval_text():
    assert str(F.POSITIVE) == "> 0" and str(F.UNIT) == "in [0, 1]"
    assert str(F.FRACTION) == "in (0, 1)" and 0.5 in F.FRACTION and 1.0 not in F.FRACTION
    assert not math.isnan(C.Config().tissue.density)
