"""Benchmark the software rasterizer at 512×512 on a face-sized ~4k-vertex textured mesh.

    python experiments/bench/bench_render.py [--json PATH] [--frames N]

The mesh is a bumpy spherical cap (64×64 grid: 4,096 vertices, 7,938 triangles, 0.2 m across,
with a noise texture) seen by ``frontal_camera(512, 512)``, so it covers about as many pixels
as the face will. Two baselines are measured in the same run on the same mesh:

- ``naive z-buffer`` (the ratio's denominator): the textbook software rasterizer, a Python loop
  over triangles that tests the pixels of each bounding box with numpy edge functions and
  depth-tests them into a z-buffer, then the same shading as ours. Same output, per-triangle
  work.
- ``painter``: sort faces far to near and fill each with one ``cv2.fillConvexPoly`` call, flat
  shaded and untextured. It does much less work per pixel (no depth buffer, no interpolation,
  no texture), so it is a floor for any per-triangle loop rather than an equivalent renderer.

Cases run round-robin; ``fps`` is 1 / the median wall time over ``--frames`` renders, and on a
machine shared with other jobs the best frame (``best fps``) and the process CPU time
(``cpu fps``) are the steadier numbers, so they are reported too, with the load average.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from functools import partial

import cv2
import numpy as np

from facejax.atomic import write_json
from facejax.render.camera import frontal_camera
from facejax.render.raster import Mesh, Renderer, _shade

WIDTH = HEIGHT = 512


def bumpy_cap(n: int = 64, radius: float = 0.12, half_width: float = 0.1, seed: int = 0) -> Mesh:
    """An n×n-vertex textured spherical cap facing +z with smooth bumps (a face stand-in)."""
    s = np.linspace(-1.0, 1.0, n)
    gx, gy = np.meshgrid(s, s)
    # Square → disc (elliptical grid mapping), so the cap's outline is round.
    x = half_width * gx * np.sqrt(1 - gy**2 / 2)
    y = half_width * gy * np.sqrt(1 - gx**2 / 2)
    z = np.sqrt(radius**2 - x**2 - y**2) - np.sqrt(radius**2 - half_width**2)
    z += 0.004 * np.sin(40 * x) * np.cos(35 * y)
    v = np.stack([x, y, z + 0.04], -1).reshape(-1, 3)
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1], i[:-1, 1:], i[1:, :-1], i[1:, 1:]
    faces = np.concatenate([np.stack([a, b, d], -1), np.stack([a, d, c], -1)]).reshape(-1, 3)
    uv = np.stack([(gx + 1) / 2, (gy + 1) / 2], -1).reshape(-1, 2)
    rng = np.random.default_rng(seed)
    noise = cv2.resize(rng.random((32, 32, 3)).astype(np.float32), (512, 512))
    tex = np.clip(255 * (0.35 + 0.5 * noise), 0, 255).astype(np.uint8)
    return Mesh(v, faces, uv=uv, texture=tex)


def painter_baseline(camera, mesh: Mesh) -> np.ndarray:
    """Naive renderer: far-to-near per-triangle ``cv2.fillConvexPoly``, flat Lambert shading."""
    R, t = np.asarray(camera.R), np.asarray(camera.t)
    K = np.asarray(camera.K)
    pc = mesh.vertices @ R.T + t
    uv = pc[:, :2] / pc[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    f = mesh.faces
    fn = np.cross(pc[f[:, 1]] - pc[f[:, 0]], pc[f[:, 2]] - pc[f[:, 0]])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    light = np.array([-0.35, -0.45, -1.0]) / np.linalg.norm([-0.35, -0.45, -1.0])
    shade = 0.2 + 0.8 * np.abs(fn @ light)
    order = np.argsort(-pc[f].mean(1)[:, 2])
    img = np.zeros((camera.height, camera.width, 3), np.uint8)
    pts = np.round(uv[f] * 16).astype(np.int32)  # 4 fractional bits
    for j in order:
        g = int(200 * shade[j])
        cv2.fillConvexPoly(img, pts[j], (g, g, g), cv2.LINE_8, 4)
    return img


def naive_zbuffer_baseline(camera, mesh: Mesh, renderer: Renderer) -> np.ndarray:
    """Per-triangle bounding-box rasterizer with a z-buffer, then our shading of its pixels."""
    W, H = camera.width, camera.height
    K, R, t = np.asarray(camera.K), np.asarray(camera.R), np.asarray(camera.t)
    pc = mesh.vertices @ R.T + t
    p = pc[:, :2] / pc[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    w = 1 / pc[:, 2]
    zbuf = np.zeros((H, W))  # 1/z, 0 = empty
    fid = np.full((H, W), -1)
    bary = np.zeros((H, W, 3), np.float32)
    for j, (a, b, c) in enumerate(mesh.faces):
        tri = p[[a, b, c]]
        x0, y0 = np.maximum(np.ceil(tri.min(0)).astype(int), 0)
        x1, y1 = np.minimum(np.floor(tri.max(0)).astype(int), [W - 1, H - 1])
        if x1 < x0 or y1 < y0:
            continue
        xs, ys = np.meshgrid(np.arange(x0, x1 + 1), np.arange(y0, y1 + 1))
        d1, d2 = tri[1] - tri[0], tri[2] - tri[0]
        area = d1[0] * d2[1] - d1[1] * d2[0]
        if area == 0:
            continue
        ex, ey = xs - tri[0, 0], ys - tri[0, 1]
        l1 = (ex * d2[1] - ey * d2[0]) / area
        l2 = (d1[0] * ey - d1[1] * ex) / area
        l0 = 1 - l1 - l2
        q = np.stack([l0 * w[a], l1 * w[b], l2 * w[c]], -1)
        iz = q.sum(-1)
        zs = zbuf[y0 : y1 + 1, x0 : x1 + 1]
        m = (l0 >= 0) & (l1 >= 0) & (l2 >= 0) & (iz > zs)
        zs[m] = iz[m]
        fid[y0 : y1 + 1, x0 : x1 + 1][m] = j
        bary[y0 : y1 + 1, x0 : x1 + 1][m] = q[m] / iz[m, None]
    pix = np.flatnonzero(fid >= 0)
    face = fid.ravel()[pix]
    f = mesh.faces[face]
    u, v = p[f, 0], p[f, 1]
    front = (u[:, 1] - u[:, 0]) * (v[:, 2] - v[:, 0]) < (u[:, 2] - u[:, 0]) * (v[:, 1] - v[:, 0])
    ray = np.stack(
        [(pix % W - K[0, 2]) / K[0, 0], (pix // W - K[1, 2]) / K[1, 1], np.ones(len(pix))], 1
    )
    view = (-ray / np.linalg.norm(ray, axis=1, keepdims=True)).astype(np.float32)
    col = _shade(
        mesh,
        face,
        bary.reshape(-1, 3)[pix],
        front,
        view,
        R.astype(np.float32),
        renderer.light,
        renderer.texture_filter,
    )
    img = renderer.background.reshape(-1, 3).copy()
    img[pix] = np.clip(col * 255 + 0.5, 0, 255).astype(np.uint8)
    return img.reshape(H, W, 3)


def time_cases(cases: dict, frames: dict) -> dict:
    """Median and best wall time and median CPU time per call for each case.

    Cases run round-robin, one call each per round, so that load from other jobs on a shared
    machine falls on all of them alike instead of on whichever ran during a busy spell.
    """
    for fn in cases.values():
        fn()  # warm caches and lazy imports
    wall = {k: [] for k in cases}
    cpu = {k: [] for k in cases}
    for i in range(max(frames.values())):
        for k, fn in cases.items():
            if i >= frames[k]:
                continue
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            wall[k].append(time.perf_counter() - t0)
            cpu[k].append(time.process_time() - c0)
    out = {}
    for k in cases:
        w, c = np.asarray(wall[k]), np.asarray(cpu[k])
        out[k] = {
            "fps": float(1 / np.median(w)),
            "best_fps": float(1 / w.min()),
            "cpu_fps": float(1 / max(np.median(c), 1e-9)),
            "ms_median": float(1e3 * np.median(w)),
            "calls": len(w),
        }
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", help="write the results here as JSON")
    ap.add_argument("--frames", type=int, default=60, help="renders per timing (default 60)")
    ap.add_argument("--no-face", action="store_true", help="skip the generic_face() row")
    args = ap.parse_args(argv)

    cam = frontal_camera(WIDTH, HEIGHT)
    mesh = bumpy_cap()
    main_name = "render (two-sided, bilinear texture)"
    base_name = "baseline: naive z-buffer (per-triangle loop)"
    painter_name = "reference: cv2.fillConvexPoly painter (flat)"
    cases = {
        main_name: partial(Renderer(cam).render, mesh),
        "render (backface culling)": partial(Renderer(cam, cull_backfaces=True).render, mesh),
        "render (2x2 supersampling)": partial(Renderer(cam, supersample=2).render, mesh),
        "render_depth": partial(Renderer(cam).render_depth, mesh),
    }
    try:  # the bundled face, when its module is present: the mesh this renderer is for
        from facejax.mesh.generic import generic_face
    except ImportError:
        generic_face = None
    if generic_face is not None and not args.no_face:
        face = generic_face()
        name = f"render generic_face() ({face.nvert} v, {face.nface} f)"
        cases[name] = partial(Renderer(cam).render, face)
    cases[base_name] = partial(naive_zbuffer_baseline, cam, mesh, Renderer(cam))
    cases[painter_name] = partial(painter_baseline, cam, mesh)
    frames = {k: args.frames for k in cases}
    frames[base_name] = max(3, args.frames // 20)
    frames["render (2x2 supersampling)"] = max(5, args.frames // 4)
    rows = time_cases(cases, frames)
    ours = Renderer(cam).render(mesh)
    naive = naive_zbuffer_baseline(cam, mesh, Renderer(cam))
    agree = float(np.mean(np.abs(ours.astype(int) - naive.astype(int)) <= 2))
    covered = int(np.isfinite(Renderer(cam).render_depth(mesh)).sum())

    main_row, base, painter = rows[main_name], rows[base_name], rows[painter_name]
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"{WIDTH}x{HEIGHT}, {mesh.vertices.shape[0]} vertices, {mesh.faces.shape[0]} triangles, "
        f"{covered} covered pixels, {os.cpu_count()} CPUs, load average {load:.2f}"
    )
    print(f"{'case':46s} {'fps':>8s} {'best fps':>9s} {'cpu fps':>8s} {'ms':>8s}")
    for name, r in rows.items():
        print(
            f"{name:46s} {r['fps']:8.1f} {r['best_fps']:9.1f} {r['cpu_fps']:8.1f} "
            f"{r['ms_median']:8.2f}"
        )
    ratio = main_row["fps"] / base["fps"]
    print(
        f"render_fps {main_row['fps']:.1f}   baseline ratio {ratio:.1f}x "
        f"(painter ratio {main_row['fps'] / painter['fps']:.2f}x)   "
        f"pixels agreeing with the naive z-buffer within 2/255: {100 * agree:.2f}%"
    )

    if args.json:
        write_json(
            args.json,
            {
                "render_fps": main_row["fps"],
                "render_best_fps": main_row["best_fps"],
                "baseline_fps": base["fps"],
                "baseline_ratio": ratio,
                "baseline": "naive z-buffer: Python loop over triangles, numpy bounding-box tests",
                "painter_fps": painter["fps"],
                "painter_ratio": main_row["fps"] / painter["fps"],
                "agreement_with_baseline": agree,
                "load_average": load,
                "width": WIDTH,
                "height": HEIGHT,
                "nvert": int(mesh.vertices.shape[0]),
                "nface": int(mesh.faces.shape[0]),
                "covered_pixels": covered,
                "cases": rows,
                "cpu_count": os.cpu_count(),
                "python": platform.python_version(),
                "numpy": np.__version__,
                "opencv": cv2.__version__,
            },
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
