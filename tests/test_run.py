"""facejax run: the registry of kinds, results folders, sweeps (resume after a kill), real kinds."""

import csv
import json
import tomllib
from pathlib import Path

import pytest

from facejax import config as C
from facejax.app import experiments as X
from facejax.app.cli import main
from facejax.app.outputs import MARKER
from facejax.errors import FacejaxError

pytestmark = pytest.mark.heavy(1)

ROOT = Path(__file__).resolve().parents[1]


def write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.fixture
def fake_kind(monkeypatch):
    """A cheap kind ``fake``: writes out.txt, returns metrics from video.fps and face.level;
    ``calls`` records the points it ran; ``fail_at`` makes that fps raise."""
    calls, state = [], {"fail_at": None, "interrupt_at": None}

    def kind(cfg, out, progress):
        fps, level = cfg.video.fps, cfg.face.level
        if fps == state["interrupt_at"]:
            raise KeyboardInterrupt  # a kill in the middle of a point
        if fps == state["fail_at"]:
            raise FacejaxError(f"video.fps: cannot do {fps:g}")
        calls.append((fps, level))
        (out / "out.txt").write_text(f"{fps} {level}\n")
        return {"score": fps * (level + 1), "nested": {"a": level}, "list": [1, 2],
                "timings_s": {"work_s": 0.01}}

    monkeypatch.setitem(X.KINDS, "simulate", kind)  # a real kind name, cheap body
    return calls, state


def test_single_run_writes_the_results_folder(tmp_path, fake_kind, capsys):
    cfg = write(tmp_path, "c.toml", '[experiment]\ncommand = "simulate"\nexpression = "happiness"'
                                    '\n[video]\nfps = 15\n')
    out = tmp_path / "out"
    assert main(["run", str(cfg), "--out", str(out), "--set", "face.level=0"]) == 0
    names = sorted(p.name for p in out.iterdir() if p.name != MARKER)
    assert names == ["config.json", "config.toml", "environment.json", "metrics.json",
                     "out.txt", "timings.json"]
    resolved = C.load_config(out / "config.toml")
    assert resolved == C.load_config(out / "config.json")
    assert resolved.face.level == 0 and resolved.video.fps == 15.0
    metrics = json.loads((out / "metrics.json").read_text())
    # The fake kind reads video.fps and face.level only: the expression it was given is
    # reported as set but never read (it had no effect), in metrics.json and on stderr.
    assert metrics == {"score": 15.0, "nested": {"a": 0}, "list": [1, 2],
                       "config_keys_not_read": ["experiment.expression"]}
    err = " ".join(capsys.readouterr().err.split())
    assert "warning:" in err and "experiment.expression set but not read by the simulate" in err
    timings = json.loads((out / "timings.json").read_text())
    assert set(timings) == {"work_s", "total_s"}
    env = json.loads((out / "environment.json").read_text())
    for key in ("versions", "python", "platform", "jax_backend", "devices", "git"):
        assert key in env, key
    assert env["versions"]["jax"] and env["device_count"] >= 1
    assert env["git"] is None or len(env["git"]["commit"]) == 40
    # Rerunning replaces an earlier results folder; a foreign folder needs --force.
    assert main(["run", str(cfg), "--out", str(out)]) == 0
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "x").write_text("mine")
    capsys.readouterr()
    assert main(["run", str(cfg), "--out", str(foreign)]) == 2
    assert "not a facejax results folder" in capsys.readouterr().err
    assert main(["run", str(cfg), "--out", str(foreign), "--force"]) == 0


def test_failed_run_leaves_nothing(tmp_path, fake_kind):
    _, state = fake_kind
    state["fail_at"] = 15.0
    cfg = write(tmp_path, "c.toml", '[experiment]\ncommand = "simulate"\n[video]\nfps = 15\n')
    assert main(["run", str(cfg), "--out", str(tmp_path / "out")]) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.toml"]


@pytest.mark.parametrize("text, message", [
    ("", "c.toml: experiment.command: expected what to run (compare, fit, neck_fit, "),
    ('[experiment]\ncommand = "simulat"\n', "c.toml:experiment.command: expected one of"),
    ('[experiment]\ncommand = "simulate"\n[sweep]\n"video.fpx" = [1]\n',
     "c.toml:sweep.video.fpx: expected a dotted config key such as 'video.fps' (section.key), "
     "got 'video.fpx' (did you mean 'video.fps'?)"),
    ('[experiment]\ncommand = "simulate"\n[sweep]\n"video.fps" = [30, -1]\n',
     "c.toml:sweep.video.fps: expected a list of values, each a number in (0, 1000], got "
     "[30, -1]"),
    ('[experiment]\ncommand = "simulate"\n[sweep]\nmode = "zip"\n"video.fps" = [1, 2]\n'
     '"face.level" = [0]\n', "c.toml:sweep: expected lists of one length with mode = 'zip'"),
    ('[experiment]\ncommand = "simulate"\nexpression = "happiness"\n[sweep]\n'
     '"experiment.timeline" = ["t.toml"]\n',
     "c.toml [sweep point 0]:experiment.timeline: expected no timeline when "
     "experiment.expression is given"),
])
def test_bad_configs_are_one_line_errors(tmp_path, capsys, fake_kind, text, message):
    cfg = write(tmp_path, "c.toml", text)
    assert main(["run", str(cfg), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1, err
    assert not (tmp_path / "out").exists()


def test_bad_set_and_missing_file(tmp_path, capsys):
    assert main(["run", str(tmp_path / "none.toml")]) == 2
    assert "none.toml: no such config file" in capsys.readouterr().err
    cfg = write(tmp_path, "c.toml", '[experiment]\ncommand = "neck_simulate"\n')
    assert main(["run", str(cfg), "--set", "neck.dt=1"]) == 2
    assert "c.toml --set:neck.dt: expected a number in (0, 0.01], got 1" in (
        capsys.readouterr().err)


def test_kinds_registry_and_error_messages():
    for name in ("simulate", "synth", "track", "fit", "neck_simulate", "neck_fit"):
        assert callable(X.KINDS[name]), name
    # every command of the schema is a kind
    assert callable(X.kind_of(C.config_from_dict({"experiment": {"command": "compare"}})))
    assert tuple(X.KINDS) == C.COMMANDS


def test_sweep_schema_round_trip():
    cfg = C.config_from_dict({"experiment": {"command": "simulate"}, "sweep": {
        "mode": "zip", "video.fps": [15, 30], "face": {"level": [0, 1]}}}, "s.toml")
    assert cfg.sweep.axes == (("video.fps", (15.0, 30.0)), ("face.level", (0, 1)))
    assert cfg.sweep.points() == [{"video.fps": 15.0, "face.level": 0},
                                  {"video.fps": 30.0, "face.level": 1}]
    assert C.config_from_dict(tomllib.loads(C.dump_toml(cfg))) == cfg
    assert C.config_from_dict(json.loads(json.dumps(C.config_to_dict(cfg)))) == cfg
    grid = C.apply_overrides(cfg, {"sweep.mode": "grid", "sweep.tissue.density": [1000, 1100]})
    assert grid.sweep.npoint == 8
    assert X.point_names(grid)[:2] == ["000_fps-15_level-0_density-1000",
                                       "001_fps-15_level-0_density-1100"]
    paths = C.config_from_dict({"sweep": {"experiment.timeline": ["a/b c.toml", "x/y.toml"],
                                          "tissue.gravity": [[0, -9.81, 0]]}})
    assert X.point_names(paths) == ["000_timeline-b_c_gravity-0_-9.81_0",
                                    "001_timeline-y_gravity-0_-9.81_0"]
    with pytest.raises(FacejaxError, match="TOML has no null"):
        C.config_from_dict({"sweep": {"fit.level": [None, 1]}})


def test_sweep_grid_summary_and_resume_after_a_kill(tmp_path, fake_kind, capsys):
    calls, state = fake_kind
    cfg = write(tmp_path, "s.toml", '[experiment]\ncommand = "simulate"\n[sweep]\n'
                                    '"video.fps" = [10, 20]\nface.level = [0, 1]\n')
    out = tmp_path / "sweep"
    state["interrupt_at"] = 20.0  # killed while building the third point
    assert main(["run", str(cfg), "--out", str(out)]) == 130
    assert calls == [(10.0, 0), (10.0, 1)]
    assert not out.exists()  # the sweep appears only when complete
    work = tmp_path / ".sweep.sweep-part"
    done = sorted(p.name for p in work.iterdir() if p.is_dir())
    assert done == ["000_fps-10_level-0", "001_fps-10_level-1"]
    rows = list(csv.DictReader(open(work / "summary.csv")))
    assert [r["point"] for r in rows] == done  # summary.csv holds the finished points
    # A hard kill can leave a half-built point behind: the restart removes it.
    (work / ".002_fps-20_level-0.dead.part").mkdir()
    (work / ".002_fps-20_level-0.dead.part" / "junk").write_text("half")
    state["interrupt_at"] = None
    capsys.readouterr()
    assert main(["run", str(cfg), "--out", str(out)]) == 0
    assert calls[2:] == [(20.0, 0), (20.0, 1)]  # finished points were skipped
    assert "4 points (2 finished before)" in capsys.readouterr().err
    assert not work.exists()
    names = sorted(p.name for p in out.iterdir() if p.name != MARKER)
    assert names == ["000_fps-10_level-0", "001_fps-10_level-1", "002_fps-20_level-0",
                     "003_fps-20_level-1", "config.json", "config.toml", "environment.json",
                     "points.json", "summary.csv"]
    rows = list(csv.DictReader(open(out / "summary.csv")))
    assert [(r["video.fps"], r["face.level"], r["score"], r["nested.a"]) for r in rows] == [
        ("10.0", "0", "10.0", "0"), ("10.0", "1", "20.0", "1"), ("20.0", "0", "20.0", "0"),
        ("20.0", "1", "40.0", "1")]
    assert rows[0]["list"] == "[1, 2]"
    point = out / "003_fps-20_level-1"
    assert sorted(p.name for p in point.iterdir()) == ["config.json", "config.toml",
                                                       "metrics.json", "out.txt", "timings.json"]
    pcfg = C.load_config(point / "config.toml")
    assert (pcfg.video.fps, pcfg.face.level, pcfg.sweep.npoint) == (20.0, 1, 0)
    assert C.load_config(out / "config.toml").sweep.npoint == 4
    # A leftover work folder of a different config is not resumed.
    state["fail_at"] = 10.0
    other = write(tmp_path, "o.toml", '[experiment]\ncommand = "simulate"\n[sweep]\n'
                                      '"video.fps" = [20, 10]\n')
    assert main(["run", str(other), "--out", str(tmp_path / "o")]) == 2
    assert "sweep point 001_fps-10: video.fps: cannot do 10" in capsys.readouterr().err
    state["fail_at"] = None
    n = len(calls)
    cfg2 = write(tmp_path, "o.toml", '[experiment]\ncommand = "simulate"\n[sweep]\n'
                                     '"video.fps" = [20, 30]\n')
    assert main(["run", str(cfg2), "--out", str(tmp_path / "o")]) == 0
    assert calls[n:] == [(20.0, 1), (30.0, 1)]


def test_neck_kinds_end_to_end_and_reproducible(tmp_path):
    """neck_simulate as a zip sweep of two identical points (same config: identical metrics),
    and neck_fit on a short pose file (static only)."""
    cfg = write(tmp_path, "n.toml", '[experiment]\ncommand = "neck_simulate"\n[neck]\n'
                                    'duration = 0.04\ntarget = [4.0, 0.0, 2.0]\ntone = 0.2\n'
                                    '[output]\nvideo = false\n[sweep]\n"neck.tone" = [0.2, 0.2]\n')
    out = tmp_path / "neck"
    assert main(["run", str(cfg), "--out", str(out)]) == 0
    a, b = (json.loads((out / n / "metrics.json").read_text())
            for n in ("000_tone-0.2", "001_tone-0.2"))
    assert a == b and a["steps"] == 40 and a["target_pose_error_deg"] < 1e-3
    assert (out / "000_tone-0.2" / "skull.png").stat().st_size > 0
    assert (out / "000_tone-0.2" / "bodies.csv").exists()
    poses = write(tmp_path, "poses.csv", "time,flex,lat,axial\n" + "".join(
        f"{0.02 * k:.2f},{0.01 * k:.4f},0,0\n" for k in range(4)))
    fit = write(tmp_path, "f.toml", f'[experiment]\ncommand = "neck_fit"\ninput = "{poses}"\n'
                                    '[neck]\ndynamic = false\n')
    assert main(["run", str(fit), "--out", str(tmp_path / "fit")]) == 0
    m = json.loads((tmp_path / "fit" / "metrics.json").read_text())
    assert m["frames"] == 4 and m["dynamic"] is False and m["unreachable_frames"] == []
    assert (tmp_path / "fit" / "activations.sto").exists()


def test_neck_cli_still_reads_its_configs(tmp_path):
    out = tmp_path / "sim"
    assert main(["neck", "simulate", "--config", str(ROOT / "configs" / "neck_tension.toml"),
                 "--duration", "0.03", "--no-video", "--out", str(out)]) == 0
    assert json.loads((out / "summary.json").read_text())["steps"] == 30


def test_input_errors_name_the_key(tmp_path, capsys):
    cfg = write(tmp_path, "t.toml", '[experiment]\ncommand = "track"\n')
    assert main(["run", str(cfg), "--out", str(tmp_path / "o")]) == 2
    assert "experiment.input: expected a video file for the track kind, got none" in (
        capsys.readouterr().err)
    cfg = write(tmp_path, "t.toml", '[experiment]\ncommand = "neck_fit"\ninput = "nope.csv"\n')
    assert main(["run", str(cfg), "--out", str(tmp_path / "o")]) == 2
    assert "experiment.input: nope.csv: no such file" in capsys.readouterr().err
    cfg = write(tmp_path, "t.toml", '[experiment]\ncommand = "fit"\n')
    assert main(["run", str(cfg), "--out", str(tmp_path / "o")]) == 2
    assert "experiment.input: expected a video, features folder or features.csv (or " in (
        capsys.readouterr().err)
    cfg = write(tmp_path, "t.toml", '[experiment]\ncommand = "simulate"\n')
    assert main(["run", str(cfg), "--out", str(tmp_path / "o")]) == 2
    assert ("experiment.expression: expected an expression or experiment.timeline for the "
            "simulate kind, got none") in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_face_kinds_end_to_end(tmp_path):
    """simulate, synth and track through facejax run on the level-0 face (slow: ~2 min), with
    the integrator, video, output and tracking keys each kind reads."""
    sim = write(tmp_path, "sim.toml", '[experiment]\ncommand = "simulate"\n'
                                      'expression = "happiness"\n[face]\nlevel = 0\n'
                                      '[integrator]\nnewton_steps = 2\ncg_rtol = 0.02\n'
                                      'equilibrium_newton_steps = 12\n'
                                      '[video]\nfps = 30\nduration = 0.1\nsupersample = 1\n'
                                      'overlay_landmarks = true\n[camera]\nwidth = 96\n'
                                      'height = 96\n[output]\ncontact_sheet = false\n'
                                      'meshes = ["ply"]\n')
    assert main(["run", str(sim), "--out", str(tmp_path / "sim")]) == 0
    m = json.loads((tmp_path / "sim" / "metrics.json").read_text())
    assert m["frames"] == 4 and m["displacement_mm"]["max"] > 0.01
    assert "config_keys_not_read" not in m, m["config_keys_not_read"]
    for f in ("video.mp4", "displacement.png", "activations.csv", "face_final.ply"):
        assert (tmp_path / "sim" / f).stat().st_size > 0, f
    assert not (tmp_path / "sim" / "contact_sheet.png").exists()
    assert not (tmp_path / "sim" / "face_final.obj").exists()
    syn = write(tmp_path, "syn.toml", '[experiment]\ncommand = "synth"\nexpression = "surprise"\n'
                                      '[face]\nlevel = 0\n[video]\nduration = 0.1\n'
                                      'head_motion = "nod"\nhead_rotation_deg = 3\n'
                                      'overlay_landmarks = true\n'
                                      '[camera]\nwidth = 160\nheight = 160\n')
    assert main(["run", str(syn), "--out", str(tmp_path / "clip")]) == 0
    assert (tmp_path / "clip" / "truth" / "landmarks2d.csv").exists()
    # A synthetic clip is the tracker's input: it never draws landmarks, and says so.
    m = json.loads((tmp_path / "clip" / "metrics.json").read_text())
    assert m["config_keys_not_read"] == ["video.overlay_landmarks"]
    trk = write(tmp_path, "trk.toml", f'[experiment]\ncommand = "track"\n'
                                      f'input = "{tmp_path / "clip" / "video.mp4"}"\n'
                                      '[face]\nlevel = 0\n[tracking]\nreinit = false\n'
                                      'min_confidence = 0.3\nmax_iterations = 20\n')
    assert main(["run", str(trk), "--out", str(tmp_path / "trk")]) == 0
    m = json.loads((tmp_path / "trk" / "metrics.json").read_text())
    assert m["frames"] == 4 and m["error_px"]["mean"] < 2.0, m
    assert "config_keys_not_read" not in m
    used = json.loads((tmp_path / "trk" / "features.json").read_text())["tracker"]
    assert (used["reinit"], used["min_confidence"], used["max_iterations"]) == (False, 0.3, 20)


KILL_SCRIPT = """
import sys, time
from pathlib import Path
from facejax.app import experiments as X
from facejax.config import load_config

def kind(cfg, out, progress):
    (out / "partial.txt").write_text("started")
    if cfg.video.fps == float(sys.argv[3]):
        time.sleep(600)  # killed here, half-way through this point
    return {"fps": cfg.video.fps}

X.KINDS["simulate"] = kind
X.run(load_config(sys.argv[1]), Path(sys.argv[2]))
"""


def test_sweep_resumes_after_sigkill(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    cfg = write(tmp_path, "s.toml", '[experiment]\ncommand = "simulate"\n[sweep]\n'
                                    '"video.fps" = [10, 20, 30]\n')
    script = write(tmp_path, "k.py", KILL_SCRIPT)
    out = tmp_path / "out"
    work = tmp_path / ".out.sweep-part"
    proc = subprocess.Popen([sys.executable, str(script), str(cfg), str(out), "30"])
    try:
        deadline = time.time() + 120
        while time.time() < deadline and not list(work.glob(".002_fps-30*")):
            time.sleep(0.2)
        assert list(work.glob(".002_fps-30*")), "the third point never started"
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert not out.exists()
    assert sorted(p.name for p in work.iterdir() if not p.name.startswith(".")) == [
        "000_fps-10", "001_fps-20", "config.json", "config.toml", "environment.json",
        "summary.csv"]
    r = subprocess.run([sys.executable, str(script), str(cfg), str(out), "-1"], timeout=120)
    assert r.returncode == 0
    assert not work.exists()
    assert [p.name for p in sorted(out.iterdir()) if p.name.startswith(".")] == [MARKER]
    rows = list(csv.DictReader(open(out / "summary.csv")))
    assert [r["fps"] for r in rows] == ["10.0", "20.0", "30.0"]
    assert json.loads((out / "points.json").read_text())["skipped_finished"] == 2
