"""Action units, expression presets, timelines, and `facejax simulate` / `facejax expressions`."""

import csv
import json

import numpy as np
import pytest

from facejax.app.cli import main
from facejax.errors import FacejaxError
from facejax.face.controls import CONTROL_NAMES, JAW_OPEN_MAX, control_bounds
from facejax.face.expressions import (
    BASIC_EXPRESSIONS,
    EXPRESSIONS,
    au_controls,
    ease,
    expression_controls,
    load_timeline,
    timeline_from_dict,
)

IDX = {n: i for i, n in enumerate(CONTROL_NAMES)}

TIMELINE = """
fps = 10
duration = 0.3
[[keyframe]]
time = 0.0
expression = "neutral"
[[keyframe]]
time = 0.2
expression = "happiness"
intensity = 0.8
easing = "linear"
[[keyframe]]
time = 0.3
aus = {AU26 = 1.0}
activations = {zygomaticus_major_l = 0.6, gaze_yaw = 0.2}
"""


def test_control_names_follow_the_canonical_scheme():
    assert len(CONTROL_NAMES) == 40
    assert CONTROL_NAMES[-5:] == ("jaw_open", "eyelid_close_l", "eyelid_close_r", "gaze_yaw",
                                  "gaze_pitch")
    lo, hi = control_bounds()
    assert hi[IDX["jaw_open"]] == JAW_OPEN_MAX and lo[IDX["gaze_yaw"]] < 0


def test_action_units_drive_their_muscles_on_both_sides():
    v = au_controls({"AU12": 0.7})
    assert v[IDX["zygomaticus_major_l"]] == v[IDX["zygomaticus_major_r"]] == pytest.approx(0.7)
    assert np.count_nonzero(v) == 2
    assert au_controls({"AU26": 1.0})[IDX["jaw_open"]] > 0
    assert au_controls({"AU43": 1.0})[IDX["eyelid_close_l"]] == 1.0
    # summed contributions are clipped to the bounds
    assert au_controls({"AU6": 1.0, "AU7": 1.0})[IDX["orbicularis_oculi_l"]] == 1.0


def test_the_six_basic_expressions_are_their_emfacs_prototypes():
    assert set(BASIC_EXPRESSIONS) | {"neutral"} == set(EXPRESSIONS)
    assert not expression_controls("neutral").any()
    happy = expression_controls("happiness")
    assert happy[IDX["zygomaticus_major_l"]] == 1.0 and happy[IDX["orbicularis_oculi_r"]] > 0
    sad = expression_controls("sadness")
    assert sad[IDX["depressor_anguli_oris_l"]] == 1.0 and sad[IDX["frontalis_medialis_r"]] > 0
    surprise = expression_controls("surprise", 0.5)
    assert surprise[IDX["jaw_open"]] > 0 and surprise[IDX["frontalis_lateralis_l"]] == 0.5
    with pytest.raises(FacejaxError, match="unknown expression 'joy'"):
        expression_controls("joy")


def test_easing_curves_start_at_zero_and_end_at_one():
    for kind in ("linear", "smooth", "ease_in_out", "ease_in", "ease_out", "step"):
        assert ease(kind, np.array([0.0, 1.0])).tolist() == [0.0, 1.0]
    assert ease("smooth", np.array(0.5)) == 0.5


def test_timeline_file_is_parsed_and_sampled(tmp_path):
    p = tmp_path / "t.toml"
    p.write_text(TIMELINE)
    tl = load_timeline(p)
    assert tl.fps == 10 and tl.duration == 0.3
    v = tl.sample([0.0, 0.1, 0.2, 0.3, 5.0])
    z = IDX["zygomaticus_major_l"]
    assert v[0, z] == 0 and v[1, z] == pytest.approx(0.4) and v[2, z] == pytest.approx(0.8)
    assert v[3, z] == pytest.approx(0.6) and v[3, IDX["gaze_yaw"]] == pytest.approx(0.2)
    assert v[4, IDX["jaw_open"]] == v[3, IDX["jaw_open"]] > 0  # held after the last key
    assert tl.frame_times(10).tolist() == pytest.approx([0.0, 0.1, 0.2, 0.3])


@pytest.mark.parametrize("data, message", [
    ({"keyframe": [{"time": 0.0, "expresion": "happiness"}]},
     r"keyframe\[0\]\.expresion: unknown key"),
    ({"keyframe": [{"time": 0.5}, {"time": 0.2}]}, r"keyframe\[1\]\.time: expected a time after"),
    ({"keyframe": [{"time": 0.0, "aus": {"AU99": 1}}]}, r"aus\.AU99: unknown action unit"),
    ({"keyframe": [{"time": 0.0, "activations": {"zygomatic_major_l": 1}}]},
     r"unknown control 'zygomatic_major_l' \(did you mean 'zygomaticus_major_l'\?\)"),
    ({"keyframe": [{"time": 0.0, "intensity": 2.0}]}, r"intensity: expected a number in \[0, 1\]"),
    ({"keyframe": [{"time": 0.0, "easing": "bounce"}]}, r"easing: expected one of"),
    ({"keyframe": [{"time": "soon"}]}, r"time: expected a number, got 'soon'"),
    ({"keyframes": []}, r"keyframes: unknown key"),
    ({}, r"keyframe: expected one or more \[\[keyframe\]\] tables"),
])
def test_bad_timelines_are_refused_with_the_key_named(data, message):
    with pytest.raises(FacejaxError, match=message):
        timeline_from_dict(data, "t.toml")


def test_expressions_command_lists_presets_and_controls(capsys):
    assert main(["expressions", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert "happiness" in info["expressions"] and "AU12" in info["action_units"]
    assert info["controls"] == list(CONTROL_NAMES)
    assert main(["expressions", "--format"]) == 0
    assert "[[keyframe]]" in capsys.readouterr().out


def test_simulate_writes_a_complete_results_folder(tmp_path, capsys):
    tl = tmp_path / "smile.toml"
    tl.write_text(TIMELINE)
    out = tmp_path / "run"
    assert main(["simulate", "--timeline", str(tl), "--level", "0", "--size", "96",
                 "--yaw", "20", "--show-landmarks", "--out", str(out)]) == 0
    names = {p.name for p in out.iterdir()}
    assert {"video.mp4", "contact_sheet.png", "activations.csv", "landmarks3d.csv",
            "face_final.glb", "face_final.obj", "summary.json", "config.json"} <= names
    rows = list(csv.reader(open(out / "activations.csv")))
    assert rows[0] == ["frame", "time", *CONTROL_NAMES] and len(rows) == 1 + 4
    lm = list(csv.reader(open(out / "landmarks3d.csv")))
    assert lm[0] == ["frame", "landmark", "x", "y", "z"] and len(lm) == 1 + 4 * 68
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 4 and summary["displacement_mm"]["max"] > 0.5
    config = json.loads((out / "config.json").read_text())
    assert config["view_deg"] == {"yaw": 20.0, "pitch": 0.0} and config["show_landmarks"]
    import cv2

    sheet = cv2.imread(str(out / "contact_sheet.png"))[..., ::-1].astype(int)
    green = np.all(np.abs(sheet - [20, 160, 40]) < 40, axis=-1)  # the landmarks' dots
    assert green.sum() > 4 * 68, green.sum()


def test_simulate_bad_input_is_one_line_and_leaves_no_folder(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[[keyframe]]\ntime = 0.0\nexpression = 'joy'\n")
    out = tmp_path / "run"
    assert main(["simulate", "--timeline", str(bad), "--level", "0", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "unknown expression 'joy'" in err and len(err.splitlines()) == 1
    assert not out.exists()
    assert main(["simulate", "--timeline", str(tmp_path / "none.toml"), "--out", str(out)]) == 2
    assert "no such timeline file" in capsys.readouterr().err
    for opt, value in (("--yaw", "120"), ("--pitch", "nan")):
        assert main(["simulate", "--expression", "happiness", opt, value, "--out",
                     str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert f"{opt} must be in" in err and len(err.splitlines()) == 1, err
    assert not out.exists()


def test_every_shipped_timeline_loads():
    from pathlib import Path

    files = sorted((Path(__file__).resolve().parents[1] / "configs" / "timelines").glob("*.toml"))
    assert files
    for path in files:
        tl = load_timeline(path)
        assert tl.duration > 0 and len(tl.times) >= 2, path.name
