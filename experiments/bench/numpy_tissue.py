"""Plain-numpy explicit step of the face lattice: the baseline of ``bench_tissue.py``.

The same semi-implicit Euler step as ``facejax.face.integrate.ExplicitEuler`` on a
``facejax.face.model.FaceModel``, with every force written analytically instead of by autodiff:

- biphasic springs: tension ``T = k L (s + (r − 1) softplus_w(s − s_t) sigmoid((s − s_t)/w))``
  along each spring (the derivative of ``forces.spring_energy``), strain ``s = |d|/L − 1``;
- Kelvin–Voigt spring damping ``γ ė`` along the spring and mass drag ``−α m v``;
- volume preservation: ``∂E/∂V = κ (V/V₀ − 1)`` times the gradient of the prism volume, the
  sum over the three tets of ``lattice.PRISM_TETS`` of ``−s det(e₁, e₂, e₃)/6`` (s: the prism's
  orientation sign, ``FaceModel.prism_sign``), whose gradient is a cross product of two edges
  per node;
- the prisms' transverse shear and its viscosity: stretched frame ``f_k = Σ_b w_kb p_b``
  (k = t₁, t₂, n), shear ``γ_a = f_a · f_n``, stress ``σ = G (γ + τ γ̇)``, nodal force
  ``−V₀ Σ_a σ_a (w_ab f_n + w_nb f_a)``;
- the skull-contact penalty ``½ k softplus_{w}(margin − gap)²`` with ``w = margin/4``;
- gravity and the external load, then ``v += dt F/m``, ``x += dt v`` and the projection out of
  the skull.

Scatters are one ``np.bincount`` per coordinate over concatenated endpoint indices (springs) or
prism-local node indices (prisms): the fast numpy idiom, several times faster than
``np.add.at``. All arrays keep the model's dtype (float32 by default), so the comparison with
the jitted float32 step is like for like.
"""

from __future__ import annotations

import numpy as np

from facejax.tissue.lattice import PRISM_TETS

# d det(e1, e2, e3) / d p_a for tet nodes a = 0..3 is a cross product of two edges:
#   p1: e2 × e3,  p2: e3 × e1,  p3: e1 × e2,  p0: −(sum of the three).


class NumpyTissue:
    """Host copy of a FaceModel's arrays with a numpy ``step(x, v, external, jaw, dt)``."""

    def __init__(self, model, scatter: str = "bincount"):
        """``scatter``: "bincount" (one ``np.bincount`` per coordinate, the default baseline) or
        "sparse" (a ``scipy.sparse`` CSR incidence-matrix product, a stronger variant)."""
        def a(leaf):
            return np.asarray(leaf)

        self.dtype = a(model.rest).dtype
        self.nvert, self.nfree = model.nvert, model.nfree
        self.nnode = model.nfree + model.nvert
        ij = a(model.spring_ij).astype(np.intp)
        self.si, self.sj = ij[:, 0].copy(), ij[:, 1].copy()
        self.sij = np.concatenate([self.si, self.sj])  # scatter index: +f on i, −f on j
        self.rest_len = a(model.spring_rest)
        k = a(model.spring_k_unit) @ a(model.layer_modulus)  # same float32 matmul as spring_k()
        self.k = k.astype(self.dtype)
        self.kl = (self.k * self.rest_len).astype(self.dtype)  # T = k L ψ'(s)
        self.gamma = (a(model.damping_time) * self.k).astype(self.dtype)
        self.s_t = a(model.biphasic_strain)
        self.ratio_m1 = a(model.biphasic_ratio) - 1
        self.width = a(model.biphasic_width)
        self.mass_damping = a(model.mass_damping)
        self.mass = a(model.node_mass)
        self.inv_mass = (1 / self.mass)[:, None].astype(self.dtype)
        prism = a(model.prism_nodes).astype(np.intp)
        self.prism_nodes = prism
        self.prism_flat = prism.ravel()
        self.tets = np.asarray(PRISM_TETS, np.intp)  # (3, 4) tets of each prism
        self.v0 = a(model.prism_rest_volume)
        self.sign = a(model.prism_sign).astype(self.dtype)  # orientation of each node order
        self.kappa = (a(model.volume_modulus_ratio) * a(model.layer_modulus)[a(model.prism_layer)]
                      ).astype(self.dtype)
        self.kappa_over_v0 = (self.kappa / self.v0).astype(self.dtype)
        self.shear_weights = a(model.prism_shear_weights)  # (nprism, 3, 6)
        self.shear_g = np.asarray(model.shear_stiffness())  # (nprism, 2, 2) Pa
        self.damping_time = self.dtype.type(a(model.damping_time))
        self.node_vertex = a(model.node_vertex).astype(np.intp)
        self.bone_rest = a(model.bone_rest)
        self.bone_normal_rest = a(model.bone_normal_rest)
        self.mandible = a(model.mandible)
        self.hinge = a(model.hinge)
        self.contact_k = a(model.contact_k)
        self.margin = a(model.contact_margin)
        self.contact_w = (0.25 * self.margin).astype(self.dtype)
        self.weight = (self.mass[:, None] * a(model.gravity)[None]).astype(self.dtype)
        self._bone_cache = None
        self.scatter = scatter
        if scatter == "sparse":
            import scipy.sparse as sp

            ns, npr = self.si.shape[0], self.prism_nodes.shape[0]
            one = np.ones(ns, self.dtype)
            self._spring_matrix = sp.csr_matrix(
                (np.concatenate([one, -one]), (self.sij, np.tile(np.arange(ns), 2))),
                shape=(self.nnode, ns))[: self.nfree]
            self._prism_matrix = sp.csr_matrix(
                (np.ones(6 * npr, self.dtype), (self.prism_flat, np.arange(6 * npr))),
                shape=(self.nnode, 6 * npr))[: self.nfree]
        elif scatter != "bincount":
            raise ValueError(f"scatter: expected 'bincount' or 'sparse', got {scatter!r}")

    # ------------------------------------------------------------------------- geometry

    def bone_pose(self, jaw: float):
        """Bone points and normals with the mandible rotated by ``jaw`` (Rodrigues)."""
        jaw = float(jaw)
        if self._bone_cache is not None and self._bone_cache[0] == jaw:
            return self._bone_cache[1], self._bone_cache[2]
        left, right = self.hinge[0], self.hinge[1]
        axis = (left - right) / np.linalg.norm(left - right)
        angle = (jaw * self.mandible).astype(self.dtype)
        c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]

        def rot(p, origin):
            r = p - origin
            along = (r @ axis)[:, None] * axis
            return origin + r * c + np.cross(axis, r) * s + along * (1 - c)

        bone = rot(self.bone_rest, 0.5 * (left + right)).astype(self.dtype)
        normal = rot(self.bone_normal_rest, np.zeros(3, self.dtype)).astype(self.dtype)
        self._bone_cache = (jaw, bone, normal)
        return bone, normal

    def _scatter(self, per_item: np.ndarray, index: np.ndarray, n: int) -> np.ndarray:
        """(n, 3) sums of ``per_item (m, 3)`` rows by ``index (m,)``: one bincount per axis."""
        out = np.empty((n, 3), self.dtype)
        for c in range(3):
            out[:, c] = np.bincount(index, per_item[:, c], minlength=n)
        return out

    # ------------------------------------------------------------------------- forces

    def force(self, x, v, external, jaw=0.0):
        """(nfree, 3) total force: −∇Π plus damping, as ``facejax.face.model.total_force``."""
        bone, normal = self.bone_pose(jaw)
        xa = np.concatenate([x, bone])
        nnode, nfree = self.nnode, self.nfree
        # springs: biphasic tension plus Kelvin–Voigt damping, both along u = d / |d|
        d = np.take(xa, self.sj, axis=0) - np.take(xa, self.si, axis=0)
        length = np.sqrt(np.einsum("ij,ij->i", d, d))
        safe = np.where(length > 0, length, 1).astype(self.dtype)
        u = d / safe[:, None]
        s = length / self.rest_len - 1
        z = (s - self.s_t) / self.width
        e = np.exp(-np.abs(z))
        over = self.width * (np.maximum(z, 0) + np.log1p(e))  # softplus_w(s − s_t)
        sig = np.where(z >= 0, 1, e) / (1 + e)  # sigmoid(z), stable both ways
        tension = self.kl * (s + self.ratio_m1 * over * sig)
        va = np.concatenate([v, np.zeros_like(bone)])
        dv = np.take(va, self.sj, axis=0) - np.take(va, self.si, axis=0)
        rate = np.einsum("ij,ij->i", dv, u)
        f = (tension + self.gamma * rate)[:, None] * u  # pulls i toward j under tension
        if self.scatter == "sparse":
            force = np.asarray(self._spring_matrix @ f)
        else:
            force = self._scatter(np.concatenate([f, -f]), self.sij, nnode)[:nfree]
        # volume preservation: F = −κ (V/V₀ − 1) ∂V/∂p, V = −s Σ_tets det / 6
        p = np.take(xa, self.prism_flat, axis=0).reshape(-1, 6, 3)  # (nprism, 6, 3)
        grad = np.zeros_like(p)  # ∂(Σ det)/∂p, prism-local
        vol6 = np.zeros(p.shape[0], self.dtype)
        for t in self.tets:
            p0 = p[:, t[0]]
            e1, e2, e3 = p[:, t[1]] - p0, p[:, t[2]] - p0, p[:, t[3]] - p0
            c23, c31, c12 = np.cross(e2, e3), np.cross(e3, e1), np.cross(e1, e2)
            vol6 -= np.einsum("ij,ij->i", e1, c23)
            grad[:, t[1]] += c23
            grad[:, t[2]] += c31
            grad[:, t[3]] += c12
            grad[:, t[0]] -= c23 + c31 + c12
        # V = s·vol6/6 (s the prism's orientation sign), so
        # F = −dE/dV · dV/dp = −κ (V/V₀ − 1) · (−s grad / 6) = s κ (V/V₀ − 1) grad / 6
        coef = self.sign * (self.kappa_over_v0 * (self.sign * vol6 / 6) - self.kappa)
        fp = (coef / 6)[:, None, None] * grad
        # transverse shear + its viscosity: σ = G (γ + τ γ̇), −V₀ Σ_a σ_a ∂γ_a/∂p
        w = self.shear_weights
        f = np.matmul(w, p)  # (nprism, 3, 3): rows f_t1, f_t2, f_n
        fd = np.matmul(w, np.take(va, self.prism_flat, axis=0).reshape(-1, 6, 3))
        gam = np.einsum("pai,pi->pa", f[:, :2], f[:, 2])
        rate = (np.einsum("pai,pi->pa", fd[:, :2], f[:, 2])
                + np.einsum("pai,pi->pa", f[:, :2], fd[:, 2]))
        strain = (gam + self.damping_time * rate)[:, :, None]
        sig = self.v0[:, None] * np.matmul(self.shear_g, strain)[:, :, 0]
        fp -= np.matmul(w[:, :2].transpose(0, 2, 1), sig[:, :, None] * f[:, 2, None, :])
        fp -= w[:, 2, :, None] * np.einsum("pa,pai->pi", sig, f[:, :2])[:, None, :]
        if self.scatter == "sparse":
            force += self._prism_matrix @ fp.reshape(-1, 3)
        else:
            force += self._scatter(fp.reshape(-1, 3), self.prism_flat, nnode)[:nfree]
        # skull contact: E = ½ k sp_w(margin − gap)², F = k sp sigmoid((margin − gap)/w) n
        n = np.take(normal, self.node_vertex, axis=0)
        gap = np.einsum("ij,ij->i", x - np.take(bone, self.node_vertex, axis=0), n)
        zc = (self.margin - gap) / self.contact_w
        ec = np.exp(-np.abs(zc))
        depth = self.contact_w * (np.maximum(zc, 0) + np.log1p(ec))
        sigc = np.where(zc >= 0, 1, ec) / (1 + ec)
        force += (self.contact_k * depth * sigc)[:, None] * n
        # gravity, external load, mass-proportional drag
        force += self.weight + external - (self.mass_damping * self.mass)[:, None] * v
        return force

    def step(self, x, v, external, jaw, dt):
        """One semi-implicit Euler step and the skull projection, as ``ExplicitEuler.step``."""
        dt = self.dtype.type(dt)
        v = v + dt * (self.force(x, v, external, jaw) * self.inv_mass)
        x = x + dt * v
        bone, normal = self.bone_pose(jaw)
        n = np.take(normal, self.node_vertex, axis=0)
        gap = np.einsum("ij,ij->i", x - np.take(bone, self.node_vertex, axis=0), n)
        inside = gap < 0
        if inside.any():
            x = x - np.where(inside, gap, 0)[:, None] * n
            vn = np.einsum("ij,ij->i", v, n)
            v = v - np.where(inside & (vn < 0), vn, 0)[:, None] * n
        return x, v

    def rollout(self, x, v, external, jaw, dt, nstep):
        for _ in range(nstep):
            x, v = self.step(x, v, external, jaw, dt)
        return x, v
