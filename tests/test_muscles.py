"""Facial muscles, jaw and eyelids on the generic face: directions, symmetry, rest, gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import REVERSE_THROUGH_SOLVES
from jax.test_util import check_grads

from facejax.face.controls import CONTROL_NAMES, face_controls
from facejax.face.integrate import EquilibriumSolver, ImplicitEuler, equilibrium, simulate
from facejax.face.model import (
    Controls,
    build_face_model,
    kinematic_guess,
    potential_energy,
    rotate_about_axis,
)
from facejax.mesh.generic import generic_face
from facejax.muscles import hill
from facejax.muscles.anatomy import MUSCLE_NAMES, place_muscles
from facejax.muscles.facial import force_length_integral, insertion_weights

pytestmark = pytest.mark.heavy(3)

SOLVER = EquilibriumSolver(newton_steps=30, tol=1e-8, cg_rtol=1e-5, cg_max_steps=400)


@pytest.fixture(scope="module")
def face():
    return generic_face(0)


@pytest.fixture(scope="module")
def model(face):
    return build_face_model(face, dtype=np.float64)


@pytest.fixture(scope="module")
def neutral(model):
    return equilibrium(model, Controls.zeros(model), solver=SOLVER)


def _activate(model, **values):
    vec = np.zeros(len(CONTROL_NAMES))
    for k, v in values.items():
        vec[CONTROL_NAMES.index(k)] = v
    return face_controls(model, jnp.asarray(vec))


def _skin_shift(model, neutral, **values):
    """(nvert, 3) m: skin displacement from the neutral face at equilibrium."""
    c = _activate(model, **values)
    st = equilibrium(model, c, x0=kinematic_guess(model, c, neutral.x), solver=SOLVER)
    return np.asarray(st.x[: model.nvert] - neutral.x[: model.nvert])


def _lm(face, name):
    return face.landmarks[name]


def test_catalogue_is_the_35_muscle_set(face):
    assert len(MUSCLE_NAMES) == 35 and MUSCLE_NAMES[-1] == "orbicularis_oris"
    assert all(n.endswith(("_l", "_r")) for n in MUSCLE_NAMES[:-1])
    kinds = {g.name: g.kind for g in place_muscles(face)}
    assert kinds["orbicularis_oris"] == kinds["orbicularis_oculi_l"] == "sphincter"
    assert kinds["frontalis_medialis_l"] == "sheet"
    assert kinds["zygomaticus_major_r"] == "linear"


def test_force_length_integral_is_the_antiderivative_of_the_hill_curve():
    s = jnp.linspace(0.55, 1.4, 19)
    d = jax.vmap(jax.grad(force_length_integral))(s)
    np.testing.assert_allclose(d, hill.dgf_active_force_length(s), rtol=1e-9, atol=1e-12)
    assert float(force_length_integral(jnp.asarray(1.0))) == 0.0


def test_zero_activation_leaves_the_neutral_face_at_rest(model, neutral):
    c = Controls.zeros(model)
    g = jax.grad(potential_energy, 1)(model, neutral.x, c)
    assert float(jnp.abs(g).max()) < 1e-6  # N: the neutral state is an equilibrium
    ctl = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (3, *a.shape)), c)
    final, _ = simulate(model, neutral, ctl, ImplicitEuler(1 / 30))
    assert float(jnp.abs(final.x - neutral.x).max()) < 1e-9


def test_zygomaticus_major_pulls_the_corner_up_back_and_out(model, neutral, face):
    d = _skin_shift(model, neutral, zygomaticus_major_l=1.0)[_lm(face, "cheilion_l")]
    assert d[1] > 3e-3 and d[2] < -1e-3 and d[0] > 0.0
    assert np.linalg.norm(d) < 0.02  # a strong smile, not a tear


def _mirrored(face):
    """The face reflected through x = 0, with left and right landmarks, rims, hinge swapped."""
    from facejax.muscles.anatomy import _IBUG_MIRROR

    def swap(name):
        if name.startswith("ibug"):
            return f"ibug{_IBUG_MIRROR[int(name[4:])]:02d}"
        if name.endswith("_l"):
            return name[:-2] + "_r"
        if name.endswith("_r"):
            return name[:-2] + "_l"
        return name

    flip = np.array([-1.0, 1.0, 1.0])
    return face.replace(
        vertices=face.vertices * flip, faces=face.faces[:, ::-1].copy(),
        landmarks={swap(k): v for k, v in face.landmarks.items()},
        rims={swap(k): v[::-1].copy() for k, v in face.rims.items()},
        hinge=(face.hinge * flip)[::-1].copy(), langer=face.langer * flip)


def _swap_side(name):
    return name[:-2] + {"_l": "_r", "_r": "_l"}[name[-2:]] if name[-2:] in ("_l", "_r") else name


def test_musculature_of_a_mirrored_face_is_the_mirrored_musculature(face):
    """Exact symmetry of the placement rules: each left muscle on the mirror image of a face is
    the mirror image of the right muscle (centre, attachment and insertion weights)."""
    mface = _mirrored(face)
    flip = np.array([-1.0, 1.0, 1.0])
    mirrored = {g.name: g for g in place_muscles(mface)}
    for g in place_muscles(face):
        h = mirrored[_swap_side(g.name)]
        np.testing.assert_allclose(h.centre * flip, g.centre, atol=1e-12, err_msg=g.name)
        np.testing.assert_allclose(h.attachment * flip, g.attachment, atol=1e-12)
        np.testing.assert_allclose(insertion_weights(mface, h), insertion_weights(face, g),
                                   atol=1e-15)


def test_mirrored_activations_give_mirrored_displacements(model, neutral, face):
    """Left muscles on the face vs right muscles on its mirror image: the lattice depends only
    on the geometry and the vertex numbering, not on the order in which each triangle lists
    its vertices (which mirroring reverses), so the responses agree to solver precision."""
    mface = _mirrored(face)
    mmodel = build_face_model(mface, dtype=np.float64)
    mneutral = equilibrium(mmodel, Controls.zeros(mmodel), solver=SOLVER)
    flip = np.array([-1.0, 1.0, 1.0])
    np.testing.assert_allclose(np.asarray(mmodel.rest) * flip, np.asarray(model.rest),
                               atol=1e-15)
    dl = _skin_shift(model, neutral, zygomaticus_major_l=0.7, depressor_labii_inferioris_l=0.4)
    dr = _skin_shift(mmodel, mneutral, zygomaticus_major_r=0.7,
                     depressor_labii_inferioris_r=0.4)
    assert np.abs(dl).max() > 3e-3
    # measured 5e-12 of the largest shift (12 % before the lattice ignored the vertex order)
    np.testing.assert_allclose(dr * flip, dl, atol=1e-6 * np.abs(dl).max())
    # and the activated side is the one that moves
    corner_l, corner_r = face.landmarks["cheilion_l"], face.landmarks["cheilion_r"]
    assert dl[corner_l, 1] > 3 * abs(dl[corner_r, 1])


@pytest.mark.parametrize("muscle, check", [
    ("depressor_anguli_oris_l", lambda d, lm: d[lm("cheilion_l"), 1] < -2e-3),
    ("frontalis_medialis_l", lambda d, lm: d[lm("ibug22"), 1] > 1.5e-3),
    ("corrugator_supercilii_l",
     lambda d, lm: d[lm("ibug24"), 1] < -0.5e-3 and d[lm("ibug24"), 0] < -1e-3),
    ("mentalis_l", lambda d, lm: d[lm("pogonion"), 1] > 1e-3),
])
def test_each_muscle_moves_its_landmarks_the_anatomical_way(model, neutral, face, muscle, check):
    d = _skin_shift(model, neutral, **{muscle: 1.0})
    assert check(d, lambda n: _lm(face, n))


def test_orbicularis_oris_draws_the_lips_to_the_centre(model, neutral, face):
    d = _skin_shift(model, neutral, orbicularis_oris=1.0)
    lm = face.landmarks
    assert d[lm["cheilion_l"], 0] < -1e-3 and d[lm["cheilion_r"], 0] > 1e-3
    assert d[lm["ibug51"], 1] < -1e-3 and d[lm["ibug57"], 1] > 1e-3


def _aperture(face, x, side="l"):
    lm = face.landmarks
    up, lo = lm[f"palpebrale_superius_{side}"], lm[f"palpebrale_inferius_{side}"]
    return float(x[up, 1] - x[lo, 1])


def test_lid_muscles_and_eyelid_control_open_and_close_the_eye(model, neutral, face):
    x0 = np.asarray(neutral.x[: model.nvert])
    a0 = _aperture(face, x0)
    assert a0 > 3e-3
    opened = x0 + _skin_shift(model, neutral, levator_palpebrae_superioris_l=1.0)
    squint = x0 + _skin_shift(model, neutral, orbicularis_oculi_l=1.0)
    closed = x0 + _skin_shift(model, neutral, eyelid_close_l=1.0)
    assert _aperture(face, opened) > a0 + 0.3e-3
    assert _aperture(face, squint) < a0 - 1e-3
    assert _aperture(face, closed) < 0.25 * a0
    assert abs(_aperture(face, closed, "r") - _aperture(face, x0, "r")) < 0.05 * a0


def test_jaw_open_parts_the_lips_as_the_hinge_predicts(model, neutral, face):
    theta = 0.3
    d = _skin_shift(model, neutral, jaw_open=theta)
    lm = face.landmarks
    top, bottom = lm["ibug62"], lm["ibug66"]
    x0 = np.asarray(neutral.x[: model.nvert])
    gap0 = np.linalg.norm(x0[top] - x0[bottom])
    gap = np.linalg.norm(x0[top] + d[top] - x0[bottom] - d[bottom])
    # The hinge's prediction: the lower lip's point carried rigidly about the hinge axis, the
    # upper lip's left where it was. The soft lips part ~80 % of that (measured 0.805): the
    # lower lip lags its bone by ~2 mm and the upper one is drawn ~2 mm down at the corners.
    left, right = np.asarray(model.hinge)
    axis = (left - right) / np.linalg.norm(left - right)
    carried = np.asarray(rotate_about_axis(x0[bottom], 0.5 * (left + right), axis,
                                           np.asarray(theta)))
    predicted = np.linalg.norm(x0[top] - carried) - gap0
    assert gap - gap0 == pytest.approx(predicted, rel=0.2)


def test_landmark_gradients_wrt_activations_pass_check_grads(model, neutral, face):
    ib = jnp.asarray(face.ibug68[[48, 51, 54, 57]])
    k = [MUSCLE_NAMES.index(n) for n in ("zygomaticus_major_l", "orbicularis_oris")]
    tight = EquilibriumSolver(newton_steps=30, tol=1e-12, cg_rtol=1e-10, cg_max_steps=2000)
    base = Controls.zeros(model)

    def landmarks(a2, jaw):
        act = jnp.zeros(len(MUSCLE_NAMES), a2.dtype).at[jnp.asarray(k)].set(a2)
        st = equilibrium(model, base.replace(activation=act, jaw=jaw), x0=neutral.x,
                         solver=tight)
        return st.x[ib] * 1e3

    check_grads(landmarks, (jnp.asarray([0.3, 0.2]), jnp.asarray(0.05)), order=1,
                modes=REVERSE_THROUGH_SOLVES, rtol=2e-4, eps=1e-4)


def test_excitation_gradient_is_finite_through_activation_dynamics(model, neutral):
    """The smooth activation blend: d(rollout)/d(excitation) is finite at u = a too."""
    base = Controls.zeros(model)

    def loss(u):
        act = jnp.zeros(len(MUSCLE_NAMES), u.dtype).at[MUSCLE_NAMES.index("mentalis_l")].set(u)
        c = base.replace(activation=act)
        ctl = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (1, *a.shape)), c)
        final, _ = simulate(model, neutral, ctl, ImplicitEuler(1 / 30))
        return jnp.sum(final.x[: model.nvert, 1])

    grad = jax.jit(jax.grad(loss))
    for u in (0.0, 0.5):
        g = grad(jnp.asarray(u))
        assert np.isfinite(float(g)) and float(g) != 0.0


def test_muscles_insert_at_the_same_places_on_a_remeshed_face(face):
    """The same landmark rules place every muscle on a finer, re-triangulated surface."""
    fine = generic_face(1)
    for g0, g1 in zip(place_muscles(face), place_muscles(fine), strict=True):
        w0, w1 = insertion_weights(face, g0), insertion_weights(fine, g1)
        c0 = (w0[:, None] * face.vertices).sum(0) / w0.sum()
        c1 = (w1[:, None] * fine.vertices).sum(0) / w1.sum()
        assert np.linalg.norm(c0 - c1) < 4e-3, g0.name
        assert np.linalg.norm(g0.attachment - g1.attachment) < 4e-3, g0.name


def test_muscles_insert_on_an_imported_face(tmp_path):
    """MediaPipe's canonical face (another topology, closed mouth and eyes): every muscle finds
    its insertion, on the correct side of the mouth corner and of the face."""
    import json

    from test_mesh_io import MEDIAPIPE_OBJ, MEDIAPIPE_TO_IBUG68

    from facejax.mesh import load_face

    if not MEDIAPIPE_OBJ.exists():
        pytest.skip(f"reference mesh {MEDIAPIPE_OBJ} not available")
    lms = tmp_path / "mediapipe.landmarks.json"
    lms.write_text(json.dumps({str(i): v for i, v in enumerate(MEDIAPIPE_TO_IBUG68)}))
    imported = load_face(MEDIAPIPE_OBJ, lms, units="cm")
    for g in place_muscles(imported):
        w = insertion_weights(imported, g)
        assert w.sum() > 0, g.name
        c = (w[:, None] * imported.vertices).sum(0) / w.sum()
        if g.name.endswith("_l"):
            assert c[0] > 0, g.name
        elif g.name.endswith("_r"):
            assert c[0] < 0, g.name
    zyg = [g for g in place_muscles(imported) if g.name == "zygomaticus_major_l"][0]
    corner = imported.vertices[imported.landmarks["cheilion_l"]]
    assert np.linalg.norm(zyg.centre - corner) < 6e-3 and zyg.attachment[1] > corner[1]
