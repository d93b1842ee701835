"""Time to refusal: how long each bad-input case takes to end in its one-line error.

    python experiments/bench/bench_refusals.py [--json PATH]

Runs each case (a hostile user's input: an output path that would lose files, a frame count
that cannot fit in memory, a missing transducer, ...) as ``facejax ...`` in a scratch folder
and prints the exit code, the seconds until it returned (Python start and the jax import
included) and the error line. The baseline, measured in the same run, is ``facejax --version``
(the interpreter and the CLI alone). Every case must exit 2, leave the user's files as they
were, and take under 5 s.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
TIMELINE = ROOT / "configs" / "timelines" / "smile_to_surprise.toml"
TARGET_S = 5.0

CASES = [
    ("D1 neck export onto a folder", ["neck", "export-mjcf", "--out", "d"]),
    ("D1 neck simulate onto a folder", ["neck", "simulate", "--out", "d"]),
    ("D2 neck export onto .", ["neck", "export-mjcf", "--out", "."]),
    ("D2 neck simulate --out ''", ["neck", "simulate", "--out", ""]),
    ("D3 simulate --out . --force", ["simulate", "--expression", "happiness", "--level", "0",
                                     "--duration", "0.1", "--out", ".", "--force"]),
    ("D5 simulate below a file", ["simulate", "--expression", "happiness", "--out",
                                  "afile/sub"]),
    ("D5 synth below a file", ["synth", str(TIMELINE), "--out", "afile/sub"]),
    ("D6 neck simulate onto a file", ["neck", "simulate", "--duration", "0.05", "--no-video",
                                      "--out", "afile"]),
    ("D7 simulate --duration 1e9", ["simulate", "--expression", "happiness", "--duration",
                                    "1e9"]),
    ("D7 neck simulate --duration 1e9", ["neck", "simulate", "--duration", "1e9", "--out",
                                         "n"]),
    ("D10 fit with a bad transducer", ["fit", "features.csv", "--method", "transducer",
                                       "--transducer", "NOT_A_TRANSDUCER", "--out", "f"]),
    ("D14 export into a missing folder", ["neck", "export-mjcf", "--out",
                                          "/nonexistent/dir/x.xml"]),
    ("argparse: --duration -1", ["simulate", "--expression", "happiness", "--duration", "-1"]),
    ("argparse: --solver adam", ["fit", "x", "--solver", "adam"]),
    ("track a corrupt video", ["track", "broken.mp4", "--out", "t"]),
]


def _scratch(folder: Path) -> None:
    (folder / "keep.txt").write_text("mine")
    (folder / "d").mkdir()
    (folder / "d" / "keep.txt").write_text("mine")
    (folder / "afile").write_text("a file")
    (folder / "broken.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42" + b"\x00" * 4000)
    with open(folder / "features.csv", "w") as fh:
        fh.write("frame,landmark,u,v,confidence\n")
        fh.writelines(f"0,{i},{200 + i},{200 + i % 7},1\n" for i in range(68))


def _run(argv: list[str], cwd: Path) -> tuple[int, float, str]:
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "facejax.app.cli", *argv], cwd=cwd,
                       capture_output=True, text=True, timeout=600)
    return r.returncode, time.perf_counter() - t, (r.stderr.strip().splitlines() or [""])[-1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", help="write the results here as JSON")
    args = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        base_rc, base_s, _ = _run(["--version"], Path(tmp))
        for name, case in CASES:
            folder = Path(tmp) / f"case{len(rows)}"
            folder.mkdir()
            _scratch(folder)
            before = sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))
            rc, sec, line = _run(case, folder)
            after = sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))
            rows.append({"case": name, "exit": rc, "seconds": round(sec, 2),
                         "files_kept": before == after, "error": line})
            shutil.rmtree(folder)
    width = max(len(r["case"]) for r in rows)
    print(f"{'case':{width}s}  exit  seconds  files kept  error")
    for r in rows:
        print(f"{r['case']:{width}s}  {r['exit']:4d}  {r['seconds']:7.2f}  "
              f"{'yes' if r['files_kept'] else 'NO':>10s}  {r['error'][:90]}")
    worst = max(r["seconds"] for r in rows)
    print(f"baseline `facejax --version`: {base_s:.2f} s; slowest refusal {worst:.2f} s "
          f"({worst / base_s:.1f}x the baseline; target {TARGET_S:g} s)")
    ok = all(r["exit"] == 2 and r["files_kept"] and r["seconds"] < TARGET_S for r in rows)
    if args.json:
        Path(args.json).write_text(json.dumps(
            {"rows": rows, "baseline_s": base_s, "machine": platform.machine(),
             "cpus": os.cpu_count(), "all_within_target": ok}, indent=2) + "\n")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
