"""The face commands `facejax info` and `facejax demo` (level 0, a few frames), errors, help."""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest

from facejax.app.cli import main

pytestmark = pytest.mark.heavy(1)

INFO_KEYS = ("surface_vertices", "nodes", "free_nodes", "springs", "elements", "layers",
             "layer_names", "total_mass_kg", "stable_dt_s", "landmarks", "level", "triangles",
             "thinned_vertices", "spring_fit_error", "stiffness_error", "tissue_thickness_mm",
             "face_height_m")
DEMO_FILES = ("config.json", "summary.json", "landmarks3d.csv", "sag.png", "sag_curve.png",
              "video.mp4", "contact_sheet.png", "gravity.mp4", "gravity_sheet.png",
              "face_final.obj", "face_final.glb",
              "preview_front.png", "preview_profile.png")


def test_info_json_has_the_figures(capsys):
    assert main(["info", "--json", "--level", "0"]) == 0
    fig = json.loads(capsys.readouterr().out)  # stdout holds only the JSON object
    for key in INFO_KEYS:
        assert key in fig, key
    nv = fig["surface_vertices"]
    assert fig["level"] == 0 and 500 < nv < 5000
    assert fig["nodes"] == 4 * nv and fig["free_nodes"] == 3 * nv
    assert fig["layers"] == 3 and len(fig["layer_names"]) == 3
    assert fig["elements"] == 3 * fig["triangles"]
    assert fig["springs"] > fig["elements"]
    assert 0.1 < fig["total_mass_kg"] < 1.0
    assert 1e-7 < fig["stable_dt_s"] < 1e-3
    assert fig["landmarks"] >= 68
    th = fig["tissue_thickness_mm"]
    assert 0 < th["min"] <= th["median"] <= th["max"] < 50
    assert 0.08 < fig["face_height_m"] < 0.16

    from rich.console import Console

    from facejax.app.commands.face import figures_table

    console = Console(record=True, width=100)
    console.print(figures_table(fig, "face"))
    text = console.export_text()
    assert "springs" in text and f"{fig['springs']:,}" in text


def test_demo_writes_a_complete_results_folder(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--level", "0", "--duration", "0.1", "--fps", "30",
                 "--expression-duration", "0.2", "--expression-fps", "10", "--size", "160",
                 "--no-fit", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert str(out) in printed and "equilibrium" in printed
    for name in DEMO_FILES:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert not [p for p in tmp_path.iterdir() if p.name != "demo"]  # no temp folder left over

    cfg = json.loads((out / "config.json").read_text())
    assert cfg["face"] == {"level": 0} and cfg["integrator"]["name"] == "implicit"
    assert math.isclose(cfg["dt_s"], 1 / 30) and cfg["frames"] == 3
    assert cfg["tissue"]["density"] > 0 and "jax" in cfg["versions"]

    s = json.loads((out / "summary.json").read_text())
    assert s["model"]["nodes"] == 4 * s["model"]["surface_vertices"]
    sag = s["sag_mm"]
    for key in ("rollout_end", "equilibrium"):
        assert math.isfinite(sag[key]["max"]) and math.isfinite(sag[key]["mean"])
        assert 0 < sag[key]["mean"] <= sag[key]["max"] < 10  # gravity sag: sub-mm to mm
    assert math.isfinite(sag["rollout_vs_equilibrium"]["max"])
    assert sag["equilibrium_mean_vertical"] < 0  # the tissue moves down
    for name in ("pronasale", "stomion", "cheilion_l", "cheilion_r", "pogonion"):
        assert math.isfinite(s["landmark_sag"][name]["equilibrium_mm"]), name
    for key in ("build_s", "compile_s", "rollout_s", "equilibrium_s", "total_s"):
        assert s["timings_s"][key] is None or s["timings_s"][key] >= 0, key
    assert s["real_time_factor"] > 0

    with open(out / "landmarks3d.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == ["frame", "time", "landmark", "x", "y", "z"]
    assert len(rows) == 4 * 68  # rest frame + 3 frames
    assert {int(r["landmark"]) for r in rows} == set(range(68))
    xyz = np.array([[float(r[c]) for c in "xyz"] for r in rows])
    assert np.all(np.isfinite(xyz)) and np.abs(xyz).max() < 0.3  # metres

    def frames(name):
        cap = cv2.VideoCapture(str(out / name))
        n = 0
        while cap.read()[0]:
            n += 1
        return n

    assert frames("gravity.mp4") == 4
    # six expressions: 3 frames each (neutral start + 2 of 0.1 s) and a 0.5 s hold of 5 frames
    assert frames("video.mp4") == 6 * (3 + 5)
    for name in ("sag.png", "sag_curve.png", "contact_sheet.png", "gravity_sheet.png",
                 "preview_front.png"):
        img = cv2.imread(str(out / name))
        assert img is not None and min(img.shape[:2]) > 100 and img.std() > 5, name


def _one_line_error(capsys, argv, *needles):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    for needle in needles:
        assert needle in err, err
    return err


def test_an_unexpected_error_is_one_line_and_keeps_its_traceback(capsys, monkeypatch):
    """A bug (not bad input) still ends in one line and exit 1, naming a file that holds the
    traceback; FACEJAX_DEBUG=1 raises it instead."""
    from facejax.app.commands import face

    def broken(args):
        raise ZeroDivisionError("a bug\nsecond line")

    monkeypatch.setattr(face, "cmd_info", broken)
    monkeypatch.delenv("FACEJAX_DEBUG", raising=False)
    assert main(["info"]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert "internal error: ZeroDivisionError: a bug" in err
    path = err.split("the traceback is in ")[1].split(";")[0]
    text = open(path).read()
    assert "Traceback" in text and "in broken" in text
    os.remove(path)
    monkeypatch.setenv("FACEJAX_DEBUG", "1")
    with pytest.raises(ZeroDivisionError):
        main(["info"])


def test_bad_face_options_exit_2_with_one_line(capsys, tmp_path):
    _one_line_error(capsys, ["info", "--level", "7"], "--level", "0-3", "7")
    _one_line_error(capsys, ["demo", "--level", "-1", "--out", str(tmp_path / "x")], "--level")
    _one_line_error(capsys, ["info", "--mesh", str(tmp_path / "face.obj")], "--landmarks")
    lm = tmp_path / "lm.json"
    lm.write_text("{}")
    _one_line_error(capsys, ["info", "--mesh", str(tmp_path / "none.obj"), "--landmarks",
                             str(lm)], "--mesh", "does not exist")
    _one_line_error(capsys, ["info", "--units", "cm"], "--units")
    _one_line_error(capsys, ["demo", "--level", "0", "--duration", "0", "--out",
                             str(tmp_path / "x")], "--duration")
    assert not (tmp_path / "x").exists()


def test_demo_refuses_a_foreign_out_folder(capsys, tmp_path):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    _one_line_error(capsys, ["demo", "--level", "0", "--out", str(out)], "--force")
    assert (out / "notes.txt").read_text() == "keep me"


@pytest.mark.parametrize("argv", [["--help"], ["info", "--help"], ["demo", "--help"]])
def test_help_exits_0(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "usage: facejax" in out
    if argv != ["--help"]:
        assert "--level" in out and "--mesh" in out


def test_help_in_a_subprocess():
    r = subprocess.run([sys.executable, "-m", "facejax.app.cli", "--help"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "info" in r.stdout and "demo" in r.stdout
