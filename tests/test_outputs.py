"""Never lose a user's files: the one results-folder policy, refusals before any work, clean
interrupts and strict inputs (each case of issue 33's table, D1-D14, as a test)."""

import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from facejax.app import outputs
from facejax.app.cli import main
from facejax.errors import FacejaxError

ROOT = Path(__file__).resolve().parents[1]
TIMELINE = ROOT / "configs" / "timelines" / "smile_to_surprise.toml"

pytestmark = pytest.mark.heavy(2)


def _refused(capsys, argv, *needles) -> str:
    """``facejax ARGV`` exits 2 with one line on stderr holding every needle."""
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse
        rc = exc.code
    err = capsys.readouterr().err.strip()
    assert rc == 2, (argv, rc, err)
    assert len(err.splitlines()) == 1, err
    for needle in needles:
        assert needle in err, (needle, err)
    return err


@pytest.fixture
def scratch(tmp_path, monkeypatch):
    """A scratch folder as the current folder, holding a user's file ``keep.txt``, a folder of
    theirs ``d/`` (with its own keep.txt) and a plain file ``afile``."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "keep.txt").write_text("mine")
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "keep.txt").write_text("mine too")
    (tmp_path / "afile").write_text("a file")
    return tmp_path


def _intact(folder: Path) -> None:
    assert (folder / "keep.txt").read_text() == "mine"
    assert (folder / "d" / "keep.txt").read_text() == "mine too"
    assert (folder / "afile").read_text() == "a file"
    assert not [p for p in folder.rglob(".*part*")], "a temporary was left behind"


# ----------------------------------------------------------------------------- D1-D7, D14


def test_d1_neck_commands_refuse_a_folder_of_the_users(scratch, capsys):
    _refused(capsys, ["neck", "export-mjcf", "--out", "d"], "is a folder")
    _refused(capsys, ["neck", "simulate", "--out", "d"], "not a facejax results folder")
    _refused(capsys, ["neck", "fit", "poses.csv", "--out", "d"], "not a facejax results folder")
    _intact(scratch)


def test_d2_the_current_folder_is_never_an_output(scratch, capsys):
    _refused(capsys, ["neck", "export-mjcf", "--out", "."], "expected a file name")
    _refused(capsys, ["neck", "simulate", "--out", ""], "got an empty one")
    _intact(scratch)


def test_d3_force_does_not_empty_the_current_folder(scratch, capsys):
    _refused(capsys, ["simulate", "--expression", "happiness", "--level", "0", "--duration",
                      "0.1", "--out", ".", "--force"], "is the current folder")
    _intact(scratch)


def test_d4_a_folder_that_cannot_be_written_is_refused_first(scratch, capsys, monkeypatch):
    ro = scratch / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    real = os.access
    # Root writes anywhere; the policy is the same, so make the folder read-only for it too.
    monkeypatch.setattr(outputs.os, "access", lambda p, mode: False if Path(p) == ro
                        else real(p, mode))
    try:
        for argv in (["simulate", "--expression", "happiness", "--out", "ro/out"],
                     ["run", str(ROOT / "configs" / "smile_sim.toml"), "--out", "ro/out"],
                     ["neck", "export-mjcf", "--out", "ro/neck.xml"]):
            _refused(capsys, argv, "permission denied")
    finally:
        ro.chmod(0o755)
    assert list(ro.iterdir()) == []


def test_d5_d6_a_path_below_a_file_or_onto_a_file(scratch, capsys):
    _refused(capsys, ["simulate", "--expression", "happiness", "--out", "afile/sub"],
             "is a file, not a folder")
    _refused(capsys, ["synth", str(TIMELINE), "--out", "afile/sub"], "is a file, not a folder")
    _refused(capsys, ["neck", "simulate", "--duration", "0.05", "--no-video", "--out", "afile"],
             "exists and is not a folder")
    _intact(scratch)


def test_d7_frame_counts_are_capped_before_any_work(scratch, capsys):
    _refused(capsys, ["simulate", "--expression", "happiness", "--duration", "1e9"],
             "at most 10000 are simulated")
    _refused(capsys, ["neck", "simulate", "--duration", "1e9", "--out", "n"],
             "at most 200000 are simulated")
    late = scratch / "late.toml"
    late.write_text('[[keyframe]]\ntime = 0.0\nexpression = "neutral"\n'
                    '[[keyframe]]\ntime = 1e12\nexpression = "happiness"\n')
    _refused(capsys, ["simulate", "--timeline", str(late)], "at most 10000 are simulated")
    _intact(scratch)


def test_d14_no_folders_planted_outside_the_current_tree(scratch, capsys, tmp_path_factory):
    elsewhere = tmp_path_factory.mktemp("elsewhere") / "not" / "there"
    _refused(capsys, ["neck", "export-mjcf", "--out", str(elsewhere / "x.xml")],
             "does not exist", "create it first")
    assert not elsewhere.parent.exists()
    # Inside the current folder, missing parents are created as asked.
    main(["neck", "export-mjcf", "--out", "new/sub/neck.xml"])
    assert (scratch / "new" / "sub" / "neck.xml").is_file()


# ----------------------------------------------------------------------------- D10, D11


def _bare_features(path: Path, nframe: int = 2) -> Path:
    """A features.csv of the 68 iBUG points and nothing beside it (another tool's output)."""
    rng = np.random.default_rng(0)
    uv = 200 + 40 * rng.normal(size=(68, 2))
    with open(path, "w") as fh:
        fh.write("frame,landmark,u,v,confidence\n")
        for k in range(nframe):
            fh.writelines(f"{k},{i},{uv[i, 0]:.3f},{uv[i, 1]:.3f},1\n" for i in range(68))
    return path


def test_d10_a_bad_transducer_folder_is_refused_before_the_model(scratch, capsys):
    feats = _bare_features(scratch / "features.csv")
    t = time.perf_counter()
    _refused(capsys, ["fit", str(feats), "--method", "transducer", "--transducer",
                      "NOT_A_TRANSDUCER", "--out", "f"], "NOT_A_TRANSDUCER")
    assert time.perf_counter() - t < 60  # no model was built (that takes minutes cold)
    assert not (scratch / "f").exists()


def test_d11_a_bare_features_table_reads_on_the_chosen_face(scratch):
    from facejax.app.commands.fit import read_input

    feats_path = _bare_features(scratch / "features.csv")
    for face in (None, {"level": 0}):
        feats, video = read_input(feats_path, scratch, None, face)
        assert feats.uv.shape == (2, 68, 2) and video is None
        assert feats.width > 200 and feats.height > 200  # an image that holds the points


# ----------------------------------------------------------------------------- D12, D13


def test_d12_mesh_pieces_apart_from_the_face_are_dropped(tmp_path, caplog):
    import trimesh

    from facejax.mesh import generic_face, load_face
    from facejax.mesh.io import save_face

    face = generic_face(0)
    path, lms = save_face(face, tmp_path / "face.obj")
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    stray = trimesh.util.concatenate([trimesh.Trimesh(face.vertices, face.faces, process=False),
                                      sphere.apply_translation([0.6, 0.0, 0.0])])
    stray.export(tmp_path / "stray.obj")
    with caplog.at_level(logging.WARNING, logger="facejax"):
        loaded = load_face(tmp_path / "stray.obj", lms)
    assert loaded.nvert == face.nvert
    assert "dropped 1 piece(s) of the mesh lying apart from the face" in caplog.text


def test_d13_duplicate_keys_in_a_landmark_file_are_refused(tmp_path):
    from facejax.mesh.io import load_landmarks

    p = tmp_path / "lm.json"
    p.write_text('{"ibug30": 12, "pronasale": 12, "ibug30": 40}')
    with pytest.raises(FacejaxError, match=r"lm\.json: the key 'ibug30' appears twice"):
        load_landmarks(p)


# ----------------------------------------------------------------------------- the rest


def test_argparse_errors_are_one_line(capsys):
    _refused(capsys, ["simulate", "--expression", "happiness", "--duration", "-1"],
             "--duration must be positive")
    _refused(capsys, ["demo", "--fps", "x"], "--fps must be a number")
    _refused(capsys, ["fit", "x", "--solver", "adam"], "invalid choice: 'adam'")


def test_a_corrupt_video_is_one_line_without_ffmpegs_messages(scratch):
    (scratch / "broken.mp4").write_bytes((ROOT / "tests" / "conftest.py").read_bytes()[:4000])
    r = subprocess.run([sys.executable, "-m", "facejax.app.cli", "track", "broken.mp4",
                        "--out", "t"], capture_output=True, text=True, cwd=scratch)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "cannot open as a video" in r.stderr and "moov" not in r.stderr


def test_timeline_activations_outside_their_bounds_are_refused(tmp_path):
    from facejax.face.expressions import load_timeline

    p = tmp_path / "t.toml"
    p.write_text("[[keyframe]]\ntime = 0.0\nactivations = {zygomaticus_major_l = -3}\n")
    with pytest.raises(FacejaxError, match=r"zygomaticus_major_l: expected a number in \[0, 1\]"):
        load_timeline(p)
    p.write_text("[[keyframe]]\ntime = 0.0\naus = {AU12 = 5}\n")
    with pytest.raises(FacejaxError, match=r"AU12: expected an intensity in \[0, 1\]"):
        load_timeline(p)


def test_expressions_format_starts_at_the_beginning(capsys):
    assert main(["expressions", "--format"]) == 0
    assert capsys.readouterr().out.startswith("Timelines are TOML files of keyframes")


def test_run_does_not_replace_another_commands_results(scratch, capsys):
    (scratch / "sim").mkdir()
    (scratch / "sim" / "config.json").write_text(json.dumps({"command": "simulate"}))
    (scratch / "sim" / "video.mp4").write_bytes(b"results of simulate")
    _refused(capsys, ["run", str(ROOT / "configs" / "smile_sim.toml"), "--out", "sim"],
             "holds the results of `facejax simulate`")
    assert (scratch / "sim" / "video.mp4").read_bytes() == b"results of simulate"


def test_force_replaces_only_once_the_new_folder_is_complete(tmp_path):
    old = tmp_path / "out"
    old.mkdir()
    (old / "old.txt").write_text("old")
    with pytest.raises(RuntimeError):  # a failure half-way: the old folder is untouched
        with outputs.results_folder(old, "simulate", force=True) as tmp:
            (tmp / "half.txt").write_text("half")
            raise RuntimeError("disk full")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    assert [p.name for p in old.iterdir()] == ["old.txt"]
    with outputs.results_folder(old, "simulate", force=True) as tmp:
        (tmp / "new.txt").write_text("new")
    assert sorted(p.name for p in old.iterdir()) == [outputs.MARKER, "new.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


# ----------------------------------------------------------------------------- every command


def _video(path: Path) -> Path:
    from facejax.vision.video import write_video

    write_video(path, np.full((3, 64, 64, 3), 120, np.uint8), fps=10)
    return path


def _commands(tmp: Path) -> dict[str, tuple[list[str], str | None]]:
    """argv before ``--out`` of every command that writes, and the suffix of the one file it
    writes (None: a results folder)."""
    cfg = tmp / "cfg.toml"
    cfg.write_text('[experiment]\ncommand = "simulate"\nexpression = "happiness"\n')
    return {
        "demo": (["demo"], None),
        "simulate": (["simulate", "--expression", "happiness"], None),
        "synth": (["synth", str(TIMELINE)], None),
        "track": (["track", str(_video(tmp / "v.mp4"))], None),
        "fit": (["fit", str(_bare_features(tmp / "features.csv"))], None),
        "run": (["run", str(cfg)], None),
        "transducer train": (["transducer", "train", "--config", str(cfg)], None),
        "neck simulate": (["neck", "simulate"], None),
        "neck fit": (["neck", "fit", "poses.csv"], None),
        "neck export-mjcf": (["neck", "export-mjcf"], ".xml"),
        "transducer generate": (["transducer", "generate", "--config", str(cfg)], ".npz"),
    }


@pytest.mark.parametrize("case", [".", "..", "home", "root", "file", "read-only"])
def test_every_command_refuses_a_bad_out(tmp_path, monkeypatch, capsys, case):
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    (work / "keep.txt").write_text("mine")
    (work / "afile").write_text("a file")
    ro = work / "ro"
    ro.mkdir()
    real = os.access
    monkeypatch.setattr(outputs.os, "access", lambda p, mode: False if Path(p) == ro
                        else real(p, mode))
    out = {".": ".", "..": "..", "home": str(Path.home()), "root": "/", "file": "afile",
           "read-only": "ro/out"}[case]
    for argv, suffix in _commands(tmp_path).values():
        if suffix and case == "file":
            continue  # a single-file output may replace a file the user names
        _refused(capsys, [*argv, "--out", out + (suffix if suffix and case == "read-only"
                                                   else "")])
    assert sorted(p.name for p in work.iterdir()) == ["afile", "keep.txt", "ro"]
    assert list(ro.iterdir()) == []


# ----------------------------------------------------------------------------- interrupts


def _start(argv: list[str], cwd: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "facejax.app.cli", *argv], cwd=cwd,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for(proc: subprocess.Popen, needle: str, timeout: float = 120.0) -> str:
    """Read the process's stderr until a line holds ``needle``."""
    seen, t0 = [], time.monotonic()
    while time.monotonic() - t0 < timeout:
        line = proc.stderr.readline()
        if not line and proc.poll() is not None:
            break
        seen.append(line)
        if needle in line:
            return "".join(seen)
    raise AssertionError(f"{needle!r} never appeared: {''.join(seen)[-2000:]}")


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_d8_d9_interrupts_stop_cleanly(tmp_path, sig, code):
    """SIGINT during the model build of ``simulate`` (it crashed, exit 139) and SIGTERM during
    ``fit`` (its temporary folder stayed): a clean stop with 128 + the signal, nothing left."""
    if sig == signal.SIGINT:
        argv, stage = (["simulate", "--expression", "happiness", "--level", "1", "--out", "o"],
                       "building face")
    else:
        argv, stage = (["fit", str(_bare_features(tmp_path / "features.csv")), "--level", "0",
                        "--out", "o"], "reduced basis")
    proc = _start(argv, tmp_path)
    try:
        _wait_for(proc, stage)
        time.sleep(0.5)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == code, err
    assert "interrupted" in err
    assert not (tmp_path / "o").exists()
    assert not [p.name for p in tmp_path.iterdir() if ".part" in p.name]


def test_a_build_waiting_for_another_process_says_so(tmp_path, caplog):
    import fcntl

    from facejax.atomic import load_or_build

    target = tmp_path / "basis.npz"
    lock = open(target.with_name(target.name + ".lock"), "w")  # noqa: SIM115
    fcntl.flock(lock, fcntl.LOCK_EX)
    lock.write("4242")
    lock.flush()
    result = {}

    def build():
        result["value"] = load_or_build(target, lambda p: None, lambda: b"built",
                                        lambda obj, fh: fh.write(obj), "reduced basis")

    with caplog.at_level(logging.WARNING, logger="facejax"):
        worker = threading.Thread(target=build)
        worker.start()
        time.sleep(0.5)
        fcntl.flock(lock, fcntl.LOCK_UN)
        lock.close()
        worker.join(10)
    assert result["value"] == b"built"
    assert "waiting for the reduced basis being built by process 4242" in caplog.text
