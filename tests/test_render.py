"""Software rasterizer: analytic silhouettes and shading, depth order, texture lookup, helpers."""

import numpy as np
import pytest
import trimesh

from facejax.errors import FacejaxError
from facejax.render.camera import Camera, frontal_camera, look_at, project
from facejax.render.raster import (
    Light,
    Mesh,
    Renderer,
    contact_sheet,
    eye_sphere,
    overlay_points,
    rasterize,
    sample_texture,
)

TARGET = np.array([0.0, 0.0, 0.08])  # what frontal_camera looks at, 0.6 m away
RADIUS_RTOL = 0.01  # projected sphere radius from the pixel count (tessellation + pixel grid)
SHADE_TOL = 2  # 8-bit levels; vertex-normal interpolation error at a pixel centre


def sphere(radius=0.05, center=TARGET, subdivisions=4, color=(1.0, 1.0, 1.0)) -> Mesh:
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    v = np.asarray(s.vertices) + center
    return Mesh(v, np.asarray(s.faces), colors=np.tile(color, (len(v), 1)))


def quad(half=0.05, z=0.08, color=None, uv=True, n=1) -> Mesh:
    """An axis-aligned square in the plane z facing +z, as an n×n grid of vertex quads."""
    s = np.linspace(-half, half, n + 1)
    gx, gy = np.meshgrid(s, s)
    v = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)], 1)
    i = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = i[:-1, :-1], i[:-1, 1:], i[1:, :-1], i[1:, 1:]
    f = np.concatenate([np.stack([a, b, d], -1), np.stack([a, d, c], -1)]).reshape(-1, 3)
    kw = {}
    if color is not None:
        kw["colors"] = np.tile(color, (len(v), 1))
    if uv:
        kw["uv"] = (v[:, :2] + half) / (2 * half)
    return Mesh(v, f, **kw)


def key_only(direction) -> Light:
    return Light(direction=direction, intensity=1.0, fill=0.0, ambient=0.0, specular=0.0)


def test_sphere_silhouette_has_the_analytic_radius():
    cam = frontal_camera(256, 256)
    r = 0.05
    depth = Renderer(cam).render_depth(sphere(r))
    covered = np.isfinite(depth)
    f = float(cam.fx)
    expected = f * r / np.sqrt(0.6**2 - r**2)  # tangent cone of half-angle asin(r/d)
    assert np.sqrt(covered.sum() / np.pi) == pytest.approx(expected, rel=RADIUS_RTOL)
    rows, cols = np.nonzero(covered)
    assert cols.mean() == pytest.approx(float(cam.cx), abs=0.5)
    assert rows.mean() == pytest.approx(float(cam.cy), abs=0.5)
    # The front of the sphere is 0.6 − r from the camera.
    assert depth[128, 128] == pytest.approx(0.6 - r, abs=2e-4)


@pytest.mark.parametrize("angle_deg", [0.0, 40.0, 70.0])
def test_lambert_cosine_law_at_the_disc_centre(angle_deg):
    cam = frontal_camera(255, 255)  # odd size: a pixel centre on the optical axis
    a = np.radians(angle_deg)
    # camera frame: −z points back at the camera; tilt the light toward image right
    r = Renderer(cam, light=key_only((np.sin(a), 0.0, -np.cos(a))), background=(0, 0, 0))
    img = r.render(sphere(0.05))
    assert abs(int(img[127, 127, 0]) - 255 * np.cos(a)) <= SHADE_TOL
    assert img[127, 127, 0] == img[127, 127, 1] == img[127, 127, 2]


def test_world_space_light_and_specular_highlight():
    cam = frontal_camera(255, 255)
    light = Light(
        direction=(0, 0, 1),
        intensity=0.5,
        fill=0,
        ambient=0,
        specular=0.4,
        shininess=20,
        space="world",
    )
    img = Renderer(cam, light=light).render(sphere(0.05))
    # light and view both along the normal at the centre: diffuse 0.5 + highlight 0.5 × 0.4
    assert abs(int(img[127, 127, 0]) - round(255 * 0.7)) <= SHADE_TOL


def test_zbuffer_keeps_the_nearer_triangle_whatever_the_order():
    cam = frontal_camera(64, 64)
    tri = np.array([[-0.05, -0.05, 0.0], [0.05, -0.05, 0.0], [0.0, 0.06, 0.0]])
    f = np.array([[0, 1, 2]])
    near = Mesh(tri + [0, 0, 0.12], f, colors=np.tile([1.0, 0, 0], (3, 1)))
    far = Mesh(tri + [0, 0, 0.02], f, colors=np.tile([0, 1.0, 0], (3, 1)))
    for meshes, near_index in (([near, far], 0), ([far, near], 1)):
        r = Renderer(cam, light=Light.unlit())
        img = r.render(meshes)
        np.testing.assert_array_equal(img[32, 32], [255, 0, 0])
        mesh_id, face_id, bary = r.render_ids(meshes)
        assert mesh_id[32, 32] == near_index and face_id[32, 32] == 0
        assert bary[32, 32].sum() == pytest.approx(1.0, abs=1e-5)
        assert r.render_depth(meshes)[32, 32] == pytest.approx(0.68 - 0.12, abs=1e-5)
        assert mesh_id[0, 0] == -1 and np.isinf(r.render_depth(meshes)[0, 0])


def test_depth_buffer_matches_brute_force_on_a_triangle_soup():
    rng = np.random.default_rng(0)
    cam = frontal_camera(64, 48)
    v = TARGET + rng.uniform(-0.06, 0.06, size=(90, 3))
    f = np.arange(90).reshape(30, 3)
    depth = Renderer(cam).render_depth(Mesh(v, f))
    # brute force: every pixel against every triangle, 1/z interpolated in screen space
    p = np.asarray(project(cam, v))
    z = (v - np.asarray(cam.center))[:, 2] * -1
    ys, xs = np.mgrid[0:48, 0:64]
    best = np.zeros((48, 64))
    for a, b, c in f:
        (x0, y0), (x1, y1), (x2, y2) = p[a], p[b], p[c]
        area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
        l1 = ((xs - x0) * (y2 - y0) - (x2 - x0) * (ys - y0)) / area
        l2 = ((x1 - x0) * (ys - y0) - (xs - x0) * (y1 - y0)) / area
        l0 = 1 - l1 - l2
        inside = (l0 > 1e-4) & (l1 > 1e-4) & (l2 > 1e-4)
        iz = l0 / z[a] + l1 / z[b] + l2 / z[c]
        best = np.where(inside & (iz > best), iz, best)
    sure = best > 0
    np.testing.assert_allclose(depth[sure], 1 / best[sure], rtol=1e-5)


def test_shared_edges_leave_no_holes_and_no_overlaps():
    cam = frontal_camera(128, 128)
    half = 0.0317  # corners off the pixel grid
    m = quad(half=half, n=9, uv=False)
    frag = rasterize(cam, [m])
    assert len(np.unique(frag.pix)) == len(frag.pix)
    lo = np.asarray(project(cam, TARGET + [-half, half, 0]))  # top-left in the image
    hi = np.asarray(project(cam, TARGET + [half, -half, 0]))
    ncols = np.ceil(hi[0]) - np.ceil(lo[0])
    nrows = np.ceil(hi[1]) - np.ceil(lo[1])
    assert len(frag.pix) == ncols * nrows


def checker_texture(cells=4, px=8):
    """(cells*px)² texture, cell (i, j) (column i, row j from the top) coloured uniquely."""
    tex = np.zeros((cells * px, cells * px, 3), np.uint8)
    for j in range(cells):
        for i in range(cells):
            tex[j * px : (j + 1) * px, i * px : (i + 1) * px] = [40 + 50 * i, 40 + 50 * j, 200]
    return tex


@pytest.mark.parametrize("tilt_deg", [0.0, 60.0])
def test_checkerboard_texture_lookup_is_upright_and_perspective_correct(tilt_deg):
    cells, half = 4, 0.05
    tex = checker_texture(cells)
    # a close camera so perspective is strong; the quad tilts about the y axis
    eye = TARGET + [0, 0, 0.15]
    R, t = look_at(eye, TARGET)
    cam = Camera(300.0, 300.0, 99.5, 99.5, R, t, 200, 200)
    a = np.radians(tilt_deg)
    rot = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    m = quad(half=half, z=0.0)
    m = Mesh((m.vertices - 0) @ rot.T + TARGET, m.faces, uv=m.uv, texture=tex)
    img = Renderer(cam, light=Light.unlit(), texture_filter="nearest").render(m)
    for iu in range(cells):
        for jv in range(cells):  # jv counts cells from the bottom (v = 0)
            local = np.array(
                [(iu + 0.5) / cells * 2 * half - half, (jv + 0.5) / cells * 2 * half - half, 0.0]
            )
            u, v = np.asarray(project(cam, rot @ local + TARGET))
            row = cells - 1 - jv  # v = 0 is the texture's bottom row
            np.testing.assert_array_equal(
                img[int(round(v)), int(round(u))], tex[row * 8 + 4, iu * 8 + 4]
            )
    if tilt_deg == 0:
        # the subject's right (x < 0) is the image's left; v = 0 (y < 0) is the image's bottom
        bl = np.asarray(project(cam, TARGET + [-0.8 * half, -0.8 * half, 0]))
        assert bl[0] < 100 and bl[1] > 100
        np.testing.assert_array_equal(img[int(bl[1]), int(bl[0])], tex[-1, 0])


def test_sample_texture_bilinear_and_nearest():
    tex = np.zeros((2, 2, 3), np.uint8)
    tex[0, 0] = 200  # top-left texel: u small, v large
    uv = np.array([[0.25, 0.75], [0.5, 0.5], [0.75, 0.25], [-3.0, 9.0]], np.float32)
    near = sample_texture(tex, uv, "nearest")
    np.testing.assert_allclose(near[:, 0] * 255, [200, 0, 0, 200], atol=1e-4)
    bil = sample_texture(tex, uv, "bilinear")
    np.testing.assert_allclose(bil[:, 0] * 255, [200, 50, 0, 200], atol=1.0)
    with pytest.raises(FacejaxError, match="texture filter"):
        sample_texture(tex, uv, "cubic")


def test_backface_culling_and_two_sided_lighting():
    cam = frontal_camera(64, 64)
    tri = np.array([[-0.05, -0.05, 0.08], [0.05, -0.05, 0.08], [0.0, 0.06, 0.08]])
    light = key_only((0.0, 0.0, -1.0))
    front = Mesh(tri, [[0, 1, 2]])
    back = Mesh(tri, [[0, 2, 1]])  # clockwise seen from the camera
    both = Renderer(cam, light=light, background=(0, 0, 0))
    culled = Renderer(cam, light=light, background=(0, 0, 0), cull_backfaces=True)
    assert culled.render(back)[32, 32].max() == 0
    assert culled.render(front)[32, 32, 0] > 150
    np.testing.assert_array_equal(both.render(back)[32, 32], both.render(front)[32, 32])
    _, _, _ = both.render_ids(back)
    assert not rasterize(cam, [back]).front.any()
    assert rasterize(cam, [front]).front.all()


def test_eye_sphere_colours_follow_the_gaze():
    cam = frontal_camera(255, 255, distance=0.1)
    r = Renderer(cam, light=Light.unlit(), background=(0, 0, 0))
    eye = eye_sphere(TARGET, 0.012, (0, 0, 1), iris_radius=0.006, pupil_radius=0.002)
    img = r.render(eye).astype(int)
    c = 127
    px_per_m = float(cam.fx) / (0.1 - 0.012)
    iris_px = int(c + 0.004 * px_per_m)  # between pupil and limbus, on the image's right
    sclera_px = int(c + 0.009 * px_per_m)
    assert img[c, c].max() < 20  # pupil
    assert img[c, iris_px, 0] > img[c, iris_px, 2] + 40  # brown iris
    assert img[c, sclera_px].min() > 200  # white sclera
    # Looking toward the subject's left (+x) moves the pupil to the image's right.
    white = Renderer(cam, light=Light.unlit(), background=(255, 255, 255))
    side = white.render(eye_sphere(TARGET, 0.012, (0.5, 0, 1.0))).astype(int)
    dark = np.argwhere(side.max(-1) < 20)
    assert dark[:, 1].mean() > c + 5
    with pytest.raises(FacejaxError, match="pupil_radius < iris_radius < radius"):
        eye_sphere(TARGET, 0.012, (0, 0, 1), iris_radius=0.002, pupil_radius=0.003)


def test_visible_uses_the_depth_buffer():
    cam = frontal_camera(128, 128)
    wall = quad(half=0.03, z=0.1, uv=False)
    r = Renderer(cam)
    pts = np.array(
        [
            [0.0, 0.0, 0.1],  # on the wall
            [0.0, 0.0, 0.05],  # hidden behind it
            [0.0, 0.0, 0.15],  # in front of it
            [0.06, 0.06, 0.05],  # beside it, unoccluded
            [3.0, 0.0, 0.0],  # outside the image
            [0.0, 0.0, 1.0],  # behind the camera
        ]
    )
    np.testing.assert_array_equal(r.visible(wall, pts), [True, False, True, True, False, False])


def test_supersampling_smooths_edges():
    cam = frontal_camera(96, 96)
    m = sphere(0.05)
    light = Light.unlit()
    hard = Renderer(cam, light=light, background=(0, 0, 0)).render(m)
    soft = Renderer(cam, light=light, background=(0, 0, 0), supersample=2).render(m)
    assert soft.shape == hard.shape
    assert len(np.unique(hard[..., 0])) <= 2
    assert len(np.unique(soft[..., 0])) > 3  # partial-coverage levels on the silhouette
    assert abs(soft[..., 0].mean() - hard[..., 0].mean()) < 1.0


def test_facemesh_like_objects_render(patch_face):
    cam = frontal_camera(64, 64, distance=0.15, target=(0, 0, 0.09))
    img = Renderer(cam).render(patch_face)
    assert img.shape == (64, 64, 3) and img[32, 32].mean() > 100


def test_overlay_points_and_contact_sheet():
    img = np.zeros((40, 60, 3), np.uint8)
    out = overlay_points(
        img,
        [[10.0, 20.0], [50.0, 5.0]],
        color=(255, 0, 0),
        radius=2,
        labels=["a", "b"],
        mask=[True, False],
    )
    assert img.max() == 0  # input untouched
    np.testing.assert_array_equal(out[20, 10], [255, 0, 0])
    assert out[5, 50].max() == 0
    sheet = contact_sheet([img, out, img], ncols=2, labels=["x", "y", "z"], pad=2)
    assert sheet.shape == (2 * 40 + 3 * 2, 2 * 60 + 3 * 2, 3)
    with pytest.raises(FacejaxError, match="at least one frame"):
        contact_sheet([], 2)
    with pytest.raises(FacejaxError, match="3 labels for 2 points"):
        overlay_points(img, [[1, 1], [2, 2]], labels=["a", "b", "c"])


def test_bad_inputs_raise_clear_errors():
    v = np.zeros((3, 3))
    with pytest.raises(FacejaxError, match="vertices must have shape"):
        Mesh(np.zeros((3, 2)), [[0, 1, 2]])
    with pytest.raises(FacejaxError, match="index vertices outside 0..2"):
        Mesh(v, [[0, 1, 3]])
    with pytest.raises(FacejaxError, match="texture but no uv"):
        Mesh(v, [[0, 1, 2]], texture=np.zeros((2, 2, 3), np.uint8))
    with pytest.raises(FacejaxError, match="colors must have shape"):
        Mesh(v, [[0, 1, 2]], colors=np.zeros((2, 3)))
    cam = frontal_camera(32, 32)
    with pytest.raises(FacejaxError, match="supersample"):
        Renderer(cam, supersample=0)
    with pytest.raises(FacejaxError, match="background"):
        Renderer(cam, background=np.zeros((5, 5, 3), np.uint8))
    with pytest.raises(FacejaxError, match="needs a Camera"):
        Renderer("camera")
    with pytest.raises(FacejaxError, match="cannot render a str"):
        Renderer(cam).render("mesh")
    with pytest.raises(FacejaxError, match="light space"):
        Light(space="screen")


def test_empty_scene_is_background():
    cam = frontal_camera(16, 8)
    img = Renderer(cam, background=(1, 2, 3)).render([])
    assert img.shape == (8, 16, 3) and (img == [1, 2, 3]).all()


def test_barycentrics_are_perspective_correct():
    cam = frontal_camera(96, 96, distance=0.2)
    a = np.radians(50)
    rot = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    m = quad(half=0.04, z=0.0, n=3, uv=False)
    m = Mesh(m.vertices @ rot.T + TARGET, m.faces)
    frag = rasterize(cam, [m])
    # the barycentric blend of a face's corners is the surface point seen through the pixel
    p = np.einsum("pk,pkc->pc", frag.bary, m.vertices[m.faces[frag.face]].astype(np.float64))
    uv = np.asarray(project(cam, p))
    np.testing.assert_allclose(uv[:, 0], frag.pix % 96, atol=0.02)
    np.testing.assert_allclose(uv[:, 1], frag.pix // 96, atol=0.02)
    np.testing.assert_allclose(frag.depth, (p - np.asarray(cam.center))[:, 2] * -1, rtol=1e-5)


def test_large_and_offscreen_triangles_cover_the_frame():
    cam = frontal_camera(80, 60)
    big = quad(half=5.0, z=0.0, color=(0.2, 0.4, 0.6), uv=False)  # far beyond the view
    img = Renderer(cam, light=Light.unlit()).render(big)
    np.testing.assert_array_equal(img.reshape(-1, 3).min(0), img.reshape(-1, 3).max(0))
    np.testing.assert_array_equal(img[0, 0], [51, 102, 153])
    # a face with a vertex behind the camera is skipped rather than drawn wrapped around
    behind = Mesh([[-0.1, -0.1, 0.08], [0.1, -0.1, 0.08], [0.0, 0.1, 2.0]], [[0, 1, 2]])
    assert len(rasterize(cam, [behind]).pix) == 0


def test_view_pose_turns_the_head_about_its_centre():
    """``--yaw/--pitch``: the pose is a rotation about the face's bounding-box centre (which
    stays where it was on screen), the yaw foreshortens the eyes' span by cos(yaw) to within
    perspective, and the turned head hides some of its far side's landmarks."""
    import cv2

    from facejax.mesh import generic_face
    from facejax.render.scene import FaceRenderer, view_pose

    face = generic_face(0)
    r = FaceRenderer(face, 256, 256, supersample=1)
    rvec, tvec = view_pose(face, 35.0, 10.0)
    rot = cv2.Rodrigues(rvec)[0]
    c = 0.5 * (face.vertices.min(0) + face.vertices.max(0))
    np.testing.assert_allclose(rot @ c + tvec, c, atol=1e-12)
    p = face.vertices[face.ibug68]
    front, turned = r.project(p), r.project(p, view_pose(face, 35.0))
    up = r.project(p, view_pose(face, 0.0, 20.0))
    # Chin up: the nose tip (30) rises on screen toward the brows, away from the chin (8).
    assert up[30, 1] < front[30, 1] and up[8, 1] - up[30, 1] > front[8, 1] - front[30, 1]
    assert turned[30, 0] > front[30, 0]  # turned to its left: the nose to the viewer's right
    span = np.linalg.norm(turned[36] - turned[45]) / np.linalg.norm(front[36] - front[45])
    assert span == pytest.approx(np.cos(np.radians(35.0)), abs=0.03)
    shown = r.visible(face.vertices, p, view_pose(face, 60.0))
    assert shown[:8].all() and not shown[9:17].all()  # the jaw's near half, not its far half
