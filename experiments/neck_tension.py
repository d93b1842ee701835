"""Tone experiment: higher co-contraction makes the head stiffer (issue 8, item 6).

    python experiments/neck_tension.py --out DIR [--config configs/neck_tension.toml]
                                       [--tones 0,0.1,0.2,0.3,0.4] [--duration S]

For each tone level, tension control (:func:`facejax.neck.control.tension_control`) gives the
72 activations that hold the skull at the config's ``target`` orientation with that
co-contraction; the neck starts at rest in that posture with those activations as background
excitation (plus the stretch reflex when ``reflex = true``), and at ``impulse_time`` the same
forward push — ``impulse`` N·s at the skull's centre of mass along +x (anterior, a flexion
push), spread over 20 ms — hits the head. The deflection is the geodesic angle between the
pushed skull and the skull of the same run without the push (which takes out any slow drift of
the held posture, reported as ``drift_deg``); its peak measures the neck's compliance.

Writes into ``--out`` (atomically: the folder appears complete or not at all):
``deflection.csv`` (one row per tone), ``traces.csv`` (deflection against time per tone),
``tone_deflection.png`` (traces and peak against tone), ``summary.json`` and ``summary.md``.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from pathlib import Path

from facejax.xla_flags import set_xla_cpu_flags

set_xla_cpu_flags()  # before jax is imported

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from facejax.atomic import atomic_folder  # noqa: E402
from facejax.config import load_config  # noqa: E402
from facejax.errors import FacejaxError  # noqa: E402
from facejax.neck import control as C  # noqa: E402
from facejax.neck import dynamics as D  # noqa: E402

DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "neck_tension.toml"
DEFAULT_TONES = (0.0, 0.1, 0.2, 0.3, 0.4)
PULSE_S = 0.02   # s, duration of the push


@eqx.filter_jit
def tone_response(model: D.NeckModel, r_target, tone, impulse, steps: int, k0: int,
                  npulse: int, reflex: bool):
    """Static solution for ``tone`` and the skull deflection (steps,) rad after the push, the
    drift (steps,) rad of the unpushed run from the held pose. ``tone`` and ``impulse`` are
    traced (one compile for every tone)."""
    dtype = model.dt.dtype
    sol = C.solve_static(model, r_target, tone=tone)
    _, _, jv, _ = D.body_jacobians(model, sol.q)
    force = jnp.zeros(3, dtype).at[0].set(impulse / (npulse * model.dt))
    tau = jv[-1] @ force
    t = jnp.arange(steps)
    tau_ext = jnp.where(((t >= k0) & (t < k0 + npulse))[:, None], tau[None, :], 0.0)
    s0 = D.NeckState(q=sol.q, qd=jnp.zeros_like(sol.q), act=sol.act, t=jnp.zeros((), dtype))

    def run(te):
        if reflex:
            return C.rollout_reflex(model, s0, C.make_reflex(model, sol.q, sol.act), te)[1]
        return D.rollout(model, s0, jnp.broadcast_to(sol.act, (steps, model.nmuscle)), te)[1]

    pushed, still = run(tau_ext), run(jnp.zeros_like(tau_ext))
    rot = jax.vmap(lambda q: C.skull_rotation(model, q))
    r_push, r_still = rot(pushed.q), rot(still.q)
    r0 = C.skull_rotation(model, sol.q)
    deflection = jax.vmap(C.rotation_angle)(r_push, r_still)
    drift = jax.vmap(lambda r: C.rotation_angle(r, r0))(r_still)
    return sol, deflection, drift, pushed.act


def parse_tones(text: str) -> list[float]:
    try:
        tones = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise FacejaxError(f"--tones: expected comma-separated numbers, got {text!r}") from None
    if not tones or any(not 0 <= v < 1 for v in tones):
        raise FacejaxError(f"--tones: each tone must be in [0, 1), got {text!r}")
    return sorted(tones)


def run_experiment(cfg: dict, tones: list[float]) -> dict:
    if cfg["target"] is None:
        raise FacejaxError("neck_tension: the config needs neck.target (flex, lat, axial, deg)")
    model = D.neck_from_config(cfg)
    dtype = model.dt.dtype
    steps = int(round(cfg["duration"] / cfg["dt"]))
    k0 = int(round(cfg["impulse_time"] / cfg["dt"]))
    npulse = max(1, int(round(PULSE_S / cfg["dt"])))
    if k0 + npulse >= steps:
        raise FacejaxError("neck_tension: the push must end before neck.duration")
    r_target = C.euler_to_matrix(*[math.radians(v) for v in cfg["target"]])
    rows, traces = [], []
    for tone in tones:
        t0 = time.perf_counter()
        sol, defl, drift, act = tone_response(model, r_target, jnp.asarray(tone, dtype),
                                              jnp.asarray(cfg["impulse"], dtype), steps, k0,
                                              npulse, bool(cfg["reflex"]))
        defl = np.degrees(np.asarray(defl, dtype=float))
        if not np.all(np.isfinite(defl)):
            raise FacejaxError(f"neck_tension: tone {tone:g} diverged (non-finite state)")
        k = int(np.argmax(defl))
        rows.append({
            "tone": tone,
            "peak_deflection_deg": float(defl[k]),
            "peak_time_s": float((k + 1) * cfg["dt"]),
            "final_deflection_deg": float(defl[-1]),
            "drift_deg": float(np.degrees(np.max(np.asarray(drift)))),
            "mean_activation": float(np.mean(np.asarray(sol.act))),
            "max_activation": float(np.max(np.asarray(sol.act))),
            "mean_activation_during_run": float(np.mean(np.asarray(act))),
            "static_pose_error_deg": float(np.degrees(float(sol.pose_error))),
            "residual_torque_max_Nm": float(np.abs(np.asarray(sol.residual)).max()),
        })
        traces.append(defl)
        print(f"tone {tone:4.2f}: peak deflection {defl[k]:7.3f} deg at "
              f"{(k + 1) * cfg['dt']:.3f} s, mean activation {rows[-1]['mean_activation']:.3f} "
              f"({time.perf_counter() - t0:.1f} s)", flush=True)
    peaks = [r["peak_deflection_deg"] for r in rows]
    times = (np.arange(steps) + 1) * cfg["dt"]
    return {
        "rows": rows, "times": times, "traces": np.stack(traces), "steps": steps,
        "impulse_window_s": [k0 * cfg["dt"], (k0 + npulse) * cfg["dt"]],
        # non-increasing at every step and lower at the highest tone than at the lowest
        "monotonic": bool(all(b <= a for a, b in zip(peaks[:-1], peaks[1:], strict=True))
                          and peaks[-1] < peaks[0]),
        "peaks_inside_window": bool(all(r["peak_time_s"] < cfg["duration"] for r in rows)),
        "stiffening_ratio": peaks[0] / peaks[-1] if peaks[-1] > 0 else math.inf,
    }


def plot(path: Path, res: dict, cfg: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = res["rows"]
    tones = [r["tone"] for r in rows]
    colors = plt.cm.viridis(np.linspace(0.0, 0.85, len(rows)))
    plt.rcParams.update({"font.size": 12})
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(13, 5), gridspec_kw={"width_ratios": [3, 2]})
    w0, w1 = res["impulse_window_s"]
    ax0.axvspan(w0, w1, color="0.85", label=f"push {cfg['impulse']:g} N·s")
    for row, tr, c in zip(rows, res["traces"], colors, strict=True):
        ax0.plot(res["times"], tr, color=c, lw=2, label=f"tone {row['tone']:.2f}")
    ax0.set_xlabel("time (s)")
    ax0.set_ylabel("skull deflection (deg)")
    ax0.set_title("Deflection after the same forward push")
    ax0.set_xlim(0, res["times"][-1])
    ax0.set_ylim(bottom=0)
    ax0.grid(alpha=0.3)
    ax0.legend(loc="upper left", fontsize=10)
    peaks = [r["peak_deflection_deg"] for r in rows]
    ax1.plot(tones, peaks, "-", color="0.4", lw=1.5, zorder=1)
    ax1.scatter(tones, peaks, c=colors, s=80, zorder=2, edgecolors="k")
    for x, y in zip(tones, peaks, strict=True):
        ax1.annotate(f"{y:.2f}°", (x, y), textcoords="offset points", xytext=(6, 6),
                     fontsize=10)
    ax1.set_xlabel("tone (co-contraction level)")
    ax1.set_ylabel("peak deflection (deg)")
    ax1.set_title("Higher tone, stiffer neck")
    ax1.set_ylim(0, 1.2 * max(peaks))
    ax1.set_xlim(min(tones) - 0.05, max(tones) + 0.08)
    ax1.grid(alpha=0.3)
    reflex = "with stretch reflex" if cfg["reflex"] else "no reflex"
    tgt = ", ".join(f"{v:g}" for v in cfg["target"])
    fig.suptitle(f"Neck tone sweep: target (flex, lat, axial) = ({tgt})°, {reflex}")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_outputs(out: Path, res: dict, cfg: dict, config_path: str) -> dict:
    rows = res["rows"]
    summary = {
        "experiment": "neck_tension",
        "config_file": config_path,
        "config": cfg,
        "tones": [r["tone"] for r in rows],
        "peak_deflection_deg": [r["peak_deflection_deg"] for r in rows],
        "higher_tone_smaller_deflection": res["monotonic"],
        "peaks_inside_window": res["peaks_inside_window"],
        "stiffening_ratio_lowest_over_highest_tone": res["stiffening_ratio"],
        "impulse_window_s": res["impulse_window_s"],
        "rows": rows,
    }
    with atomic_folder(out) as tmp:
        with open(tmp / "deflection.csv", "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(rows[0]))
            w.writeheader()
            for r in rows:
                w.writerow({k: f"{v:.6g}" for k, v in r.items()})
        with open(tmp / "traces.csv", "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["time"] + [f"deflection_deg_tone_{r['tone']:g}" for r in rows])
            for k, t in enumerate(res["times"]):
                w.writerow([f"{t:.4f}"] + [f"{tr[k]:.6g}" for tr in res["traces"]])
        plot(tmp / "tone_deflection.png", res, cfg)
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        lines = [
            "# Neck tone experiment",
            "",
            f"Target orientation (flex, lat, axial): {tuple(cfg['target'])} deg; "
            f"push {cfg['impulse']:g} N·s forward at the skull COM at {cfg['impulse_time']:g} s "
            f"over {PULSE_S * 1000:g} ms; stretch reflex {'on' if cfg['reflex'] else 'off'}; "
            f"{cfg['duration']:g} s at dt = {cfg['dt']:g} s, {cfg['curves']} curves.",
            "",
            "| tone | mean activation | peak deflection (deg) | peak time (s) | drift (deg) |",
            "|---:|---:|---:|---:|---:|",
        ]
        for r in rows:
            lines.append(f"| {r['tone']:.2f} | {r['mean_activation']:.3f} | "
                         f"{r['peak_deflection_deg']:.3f} | {r['peak_time_s']:.3f} | "
                         f"{r['drift_deg']:.4f} |")
        verdict = ("Higher tone gives a smaller (or equal) deflection at every step"
                   if res["monotonic"] else "Deflection does NOT fall monotonically with tone")
        if not res["peaks_inside_window"]:
            verdict += " (some peaks are at the end of the run: lengthen neck.duration)"
        lines += ["", f"{verdict}: the peak falls {res['stiffening_ratio']:.2f}× from tone "
                  f"{rows[0]['tone']:g} to {rows[-1]['tone']:g}.", ""]
        (tmp / "summary.md").write_text("\n".join(lines))
    return summary


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default=str(DEFAULT_CONFIG), help="TOML with a [neck] table")
    ap.add_argument("--out", required=True, help="results folder")
    ap.add_argument("--tones", default=",".join(f"{t:g}" for t in DEFAULT_TONES),
                    help="comma-separated tone levels in [0, 1)")
    ap.add_argument("--duration", type=float, help="simulated seconds (overrides the config)")
    args = ap.parse_args(argv)
    try:
        cfg = load_config(args.config).neck.as_dict()
        if args.duration is not None:
            if not args.duration > 0:
                raise FacejaxError(f"--duration must be > 0, got {args.duration}")
            cfg["duration"] = args.duration
        res = run_experiment(cfg, parse_tones(args.tones))
        summary = write_outputs(Path(args.out), res, cfg, args.config)
    except FacejaxError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"wrote {args.out}: higher tone -> smaller deflection: "
          f"{summary['higher_tone_smaller_deflection']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
