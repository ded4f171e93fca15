"""The gripper's linear mechanics for the virtual lab: the real vacuum and contact compliance.

The thresholded design (one material per element, ``E = s E_k``, ``s`` the
stiffness scale) is analysed on the design's own scene through
:class:`fem.analysis.Model` (its grid, element matrices, boundary conditions,
Darcy model and coupling ``T``), with two changes that a lab needs:

* only solid elements are assembled, and solid islands not attached to a
  support are dropped: void carries nothing and the system shrinks to the
  nodes of the solid (no ``E_min``);
* the Darcy coefficients are those of the crisp topology ``r_1 in {0, 1}``.

Vacuum. The Darcy problem ``A p = 0`` (prescribed port and atmosphere
pressures) is linear in the port pressure, so one solve gives the field
``p_1`` for a port at -1 kPa, the load ``f_1 = -T p_1`` and the free response
``u_1 = K^{-1} f_1`` (mm per kPa). The flow power ``EL = p^T A p = G p_port^2``
gives the design's conductance ``G``; the empty domain's ``G_open`` (one more
pressure solve) scales it to the leak ratio ``rho = G / G_open``.

Mirror. A half model (``symmetry = ["xmin"]``) stands for the full gripper,
its mirror image ``m(x, y, z) = (-x, y, z)`` with ``M = diag(-1, 1, 1)``. A
load on the full gripper splits into a symmetric and an antisymmetric part;
each is the half model with ``u_x = 0`` (symmetric) or ``u_y = u_z = 0``
(antisymmetric) on the plane, loaded with half the symmetric or antisymmetric
part (the plane's nodes are shared by both halves). For a unit load ``e_b`` at
half node ``j`` on side ``sigma`` (+1 the model's half, -1 its mirror), the
displacement ``a`` at half node ``i`` on side ``tau`` is

.. math::

    C_{(i\\tau a),(j\\sigma b)} = \\tfrac12 s_{\\tau a} s_{\\sigma b}
        \\left(Z^s_{ia,jb} + \\tau\\sigma Z^a_{ia,jb}\\right),\\qquad
    s_{\\sigma b} = \\sigma \\text{ for } b = x,\\ 1 \\text{ otherwise}

with ``Z^s, Z^a`` the half models' compliances between the candidate dofs:
three solves per candidate node and model, all with the one factor of each.
A scene without the ``xmin`` symmetry is taken as the full gripper (``C = Z^s``).

Peak strain (for wear): the largest principal strain at every solid
element's centre under a displacement field (the free vacuum response, or
the collapsed state of :mod:`loop.lab.virtual`), per material.

The scene's nodal loads and output spring are not used (the lab's object is
modelled by contact); its supports and the ``xmin`` symmetry are.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.sparse import identity

from fem.errors import FemError
from loop.errors import LoopError

#: Weak elastic foundation of a mechanism's stiffness matrix, relative to its largest diagonal entry.
FOUNDATION_RATIO = 1e-9

__all__ = ["GripperMechanics", "Surface"]

DOUBLE = ("direct", {"precision": "double"})


@dataclass(frozen=True)
class Surface:
    """Exposed solid surface nodes of the half model (candidates for contact).

    Attributes
    ----------
    nodes : ndarray of int
        Node indices of the half model's grid.
    coords : ndarray, shape (n, 3)
        Their coordinates (mm).
    area_mm2 : ndarray, shape (n, 3)
        Tributary area vectors in the full gripper: a quarter of every exposed element face they
        bound times its outward normal (on the mirror plane, the mirror image's faces too). A
        contact with normal ``n`` (from the obstacle to the node) sees ``A = -a . n``.
    on_plane : ndarray of bool
        Nodes on the mirror plane x = 0 (one copy in the full gripper).
    """

    nodes: np.ndarray
    coords: np.ndarray
    area_mm2: np.ndarray
    on_plane: np.ndarray


class GripperMechanics:
    """Linear FE model of a thresholded design, mirrored to the full gripper.

    Parameters
    ----------
    scene : fem.scene.Scene
        The design's scene (3D).
    material_map : ndarray of int
        Grid-shaped; 0 void, k material k of the scene's cascade.
    stiffness_scale : float
        Multiplies every modulus.
    """

    def __init__(self, scene, material_map: np.ndarray, stiffness_scale: float = 1.0) -> None:
        from fem.analysis import Model
        from fem.physics.elements import shape_functions, strain_displacement
        from fem.solve import make_solver

        t0 = time.perf_counter()
        if scene.dim != 3:
            raise LoopError(f"scene {scene.name}: the virtual lab needs a 3D scene (the objects are 3D)")
        extra = [s for s in scene.symmetry if s != "xmin"]
        if extra:
            raise LoopError(f"scene {scene.name}: symmetry {extra}: the virtual lab mirrors the half model about "
                            "xmin only; give the other halves explicitly")
        g = self.grid = scene.grid
        mm = np.asarray(material_map)
        if mm.shape != g.shape:
            raise LoopError(f"material_map has shape {mm.shape}, the scene's grid is {g.shape}")
        if mm.max(initial=0) > scene.n_materials:
            raise LoopError(f"material_map holds material {int(mm.max())}; the scene has {scene.n_materials}")
        self.scene = scene
        self.mirrored = "xmin" in scene.symmetry
        self._make_solver = make_solver
        self.model = model = Model(scene, naive=True)
        self.timings: dict[str, float] = {"model_setup_s": time.perf_counter() - t0}

        self.foundation = False  # True when the structure is a mechanism and needed a weak foundation
        self.fixed_support = self._support_dofs()
        self._keep_attached(g.to_flat(mm))
        self.element_material = g.to_flat(mm)[self.kept_elements]
        moduli = np.array([0.0] + [m.material.youngs_modulus_MPa for m in scene.materials])
        self.element_modulus = stiffness_scale * moduli[self.element_material]
        node_kept = np.zeros(g.n_nodes, dtype=bool)
        node_kept[g.element_nodes[self.kept_elements].ravel()] = True
        self.node_kept = node_kept
        dof_kept = np.repeat(node_kept, 3)
        self.plane_nodes = np.zeros(g.n_nodes, dtype=bool)
        if self.mirrored:
            self.plane_nodes[np.abs(g.node_coords[:, 0] - g.origin[0]) <= 1e-3 * min(g.h)] = True
        self.free_s = dof_kept & model.free_u
        fixed_a = self.fixed_support.copy()
        plane = np.nonzero(self.plane_nodes)[0]
        fixed_a[3 * plane + 1] = True
        fixed_a[3 * plane + 2] = True
        self.free_a = dof_kept & ~fixed_a
        self.empty = not self.kept_elements.size
        self._solver_a = None
        shape = np.asarray(g.h)
        self._B0 = strain_displacement(shape_functions(np.full(3, 0.5))[1] / shape[:, None])
        if not self.empty:
            t = time.perf_counter()
            self._solver_s = self._factor(self.free_s, "symmetric")
            self.timings["factor_symmetric_s"] = time.perf_counter() - t
        t = time.perf_counter()
        self._vacuum()
        self.timings["vacuum_s"] = time.perf_counter() - t

    # --- set-up ------------------------------------------------------------------------
    def _support_dofs(self) -> np.ndarray:
        g = self.grid
        fixed = np.zeros(g.n_dofs, dtype=bool)
        for sup in self.scene.supports:
            nodes = sup.where.nodes(g)
            for c in sup.components:
                fixed[3 * nodes + "xyz".index(c)] = True
        return fixed

    def _keep_attached(self, flat: np.ndarray) -> None:
        """Solid elements in node-connected components that touch a supported node."""
        g = self.grid
        labels, _ = ndimage.label(g.to_field(flat) > 0, structure=np.ones((3, 3, 3), dtype=bool))
        lab = g.to_flat(labels)
        supported_node = np.zeros(g.n_nodes, dtype=bool)
        supported_node[np.nonzero(self.fixed_support)[0] // 3] = True
        touching = supported_node[g.element_nodes].any(axis=1) & (lab > 0)
        keep = np.isin(lab, np.unique(lab[touching])) & (lab > 0)
        self.kept_elements = np.nonzero(keep)[0]
        self.dropped_elements = int(np.count_nonzero(lab > 0) - self.kept_elements.size)

    def _factor(self, free: np.ndarray, which: str):
        from fem.physics.assembly import assemble_coo

        g, em = self.grid, self.model.elements
        K = assemble_coo(g.element_dofs[self.kept_elements], g.n_dofs, free, em.stiffness, self.element_modulus)
        solver = self._make_solver(DOUBLE, None, f"virtual lab {which} elasticity")
        try:
            solver.prepare(K)
        except FemError:
            # a mechanism: parts joined to the rest only along an edge or at a corner (or a support at one
            # node) leave a zero pivot. Give every dof a weak foundation, FOUNDATION_RATIO of the largest
            # diagonal entry: the loose part then shows as a huge compliance (it holds nothing) instead of
            # stopping the whole plan.
            K = K + FOUNDATION_RATIO * abs(K.diagonal()).max() * identity(K.shape[0], format="csr")
            solver = self._make_solver(DOUBLE, None, f"virtual lab {which} elasticity (weak foundation)")
            solver.prepare(K)
            self.foundation = True
        return solver

    def _solve(self, solver, rhs: np.ndarray, what: str) -> np.ndarray:
        x, info = solver.solve(rhs)
        if not info.converged:
            raise LoopError(f"design on scene {self.scene.name}: the {what} solve failed ({info.reason}); "
                            "the thresholded structure may be a mechanism (check supports and connectivity)")
        return x

    def _pressure(self, kc: np.ndarray, dc: np.ndarray) -> tuple[np.ndarray, float]:
        """Darcy field for the scene's prescribed pressures and its flow power ``p^T A p``."""
        from fem.physics.assembly import assemble_coo

        g, em, model = self.grid, self.model.elements, self.model
        en = g.element_nodes
        A = assemble_coo(en, g.n_nodes, model.free_p, em.conductance, kc) \
            + assemble_coo(en, g.n_nodes, model.free_p, em.drainage, dc)
        pe = model.p_bar[en]
        ye = kc[:, None] * (pe @ em.conductance) + dc[:, None] * (pe @ em.drainage)
        resid = np.bincount(en.ravel(), weights=ye.ravel(), minlength=g.n_nodes)
        solver = self._make_solver(DOUBLE, None, "virtual lab darcy")
        solver.prepare(A.tocsr())
        p = model.p_bar.copy()
        p[model.free_p] = self._solve(solver, -resid[model.free_p], "pressure")
        pe = p[en]
        power = float(np.sum(kc * np.einsum("ij,ij->i", pe @ em.conductance, pe))
                      + np.sum(dc * np.einsum("ij,ij->i", pe @ em.drainage, pe)))
        return p, power

    def _vacuum(self) -> None:
        g, model = self.grid, self.model
        self.u1 = np.zeros(g.n_dofs)
        self.p1_MPa = np.zeros(g.n_nodes)
        self.leak_ratio = 0.0
        self.conductance = 0.0
        darcy = self.scene.darcy
        if darcy is None or self.empty:
            self.stroke_per_kPa_mm = 0.0
            return
        p_port = float(model.p_bar[np.argmax(np.abs(model.p_bar))])
        if p_port == 0.0:
            self.stroke_per_kPa_mm = 0.0
            return
        r1 = np.zeros(g.n_elements)
        r1[self.kept_elements] = 1.0
        kc, dc, _, _ = darcy.coefficients(r1)
        p, power = self._pressure(kc, dc)
        _, power_open = self._pressure(np.full(g.n_elements, darcy.kv), np.zeros(g.n_elements))
        self.conductance = power / p_port**2
        self.leak_ratio = power / power_open if power_open > 0 else 0.0
        self.p1_MPa = p * (1e-3 / abs(p_port)) * (1.0 if p_port < 0 else -1.0)
        f1 = -(model.T @ self.p1_MPa)
        self.u1[self.free_s] = self._solve(self._solver_s, f1[self.free_s], "vacuum")
        disp = np.linalg.norm(self.u1.reshape(-1, 3)[self.node_kept], axis=1)
        self.stroke_per_kPa_mm = float(disp.max()) if disp.size else 0.0

    # --- queries -------------------------------------------------------------------------
    def surface(self) -> Surface:
        """Exposed faces of the kept solid (the mirror plane is interior; fully fixed nodes are left out)."""
        g = self.grid
        solid = np.zeros(g.n_elements, dtype=bool)
        solid[self.kept_elements] = True
        S = g.to_field(solid)
        area = np.zeros((g.n_nodes, 3))
        h = g.h
        ijk = np.indices(g.shape).reshape(3, -1)
        for axis in range(3):
            face_area = h[(axis + 1) % 3] * h[(axis + 2) % 3]
            for side in (-1, 1):
                neighbour = np.zeros_like(S)
                src = [slice(None)] * 3
                dst = [slice(None)] * 3
                if side == 1:
                    dst[axis], src[axis] = slice(0, -1), slice(1, None)
                else:
                    dst[axis], src[axis] = slice(1, None), slice(0, -1)
                neighbour[tuple(dst)] = S[tuple(src)]
                if side == -1 and axis == 0 and self.mirrored:
                    neighbour[0] = S[0]
                exposed = (S & ~neighbour).reshape(-1)
                i, j, k = ijk[:, exposed]
                base = [i, j, k]
                base[axis] = base[axis] + (1 if side == 1 else 0)
                others = [a for a in range(3) if a != axis]
                for o1 in (0, 1):
                    for o2 in (0, 1):
                        c = list(base)
                        c[others[0]] = c[others[0]] + o1
                        c[others[1]] = c[others[1]] + o2
                        np.add.at(area[:, axis], g.node_index(*c), 0.25 * face_area * side)
        if self.mirrored:
            area[self.plane_nodes] *= 2.0  # the mirror image's faces meet there too: one node of the full gripper
        fixed_node = self._fixed_node_mask()
        nodes = np.nonzero((np.abs(area).sum(axis=1) > 0) & ~fixed_node)[0]
        return Surface(nodes, g.node_coords[nodes], area[nodes], self.plane_nodes[nodes])

    def _fixed_node_mask(self) -> np.ndarray:
        return self.fixed_support.reshape(-1, 3).all(axis=1)

    def free_displacement(self, nodes: np.ndarray, sides: np.ndarray) -> np.ndarray:
        """Vacuum response per kPa ``(n, 3)`` at half nodes on sides +1 / -1 (mirrored)."""
        u = self.u1.reshape(-1, 3)[nodes].copy()
        u[:, 0] *= sides
        return u

    def symmetric_response(self, nodes: np.ndarray, forces: np.ndarray) -> np.ndarray:
        """Half-model displacement (all dofs) under a mirror-symmetric load.

        ``forces`` ``(n, 3)`` act at half nodes ``nodes`` on the model's side and mirrored on the other;
        a node on the mirror plane is one node of the full gripper, so the half model carries half
        its force.
        """
        g = self.grid
        f = np.zeros(g.n_dofs)
        w = np.where(self.plane_nodes[nodes], 0.5, 1.0)
        np.add.at(f, (3 * np.asarray(nodes)[:, None] + np.arange(3)).ravel(), (forces * w[:, None]).ravel())
        u = np.zeros(g.n_dofs)
        if not self.empty:
            u[self.free_s] = self._solve(self._solver_s, f[self.free_s], "contact response")
        return u

    def peak_strains(self, percentile: float, u: np.ndarray | None = None) -> dict[int, float]:
        """Per material index k: the ``percentile`` of the max principal strain (>= 0) of the field ``u``.

        ``u`` defaults to the free vacuum response per kPa (``u_1``).
        """
        if self.empty:
            return {}
        g = self.grid
        field = self.u1 if u is None else u
        eps = field[g.element_dofs[self.kept_elements]] @ self._B0.T
        xx, yy, zz, yz, xz, xy = eps.T
        T = np.stack([np.stack([xx, xy / 2, xz / 2], -1), np.stack([xy / 2, yy, yz / 2], -1),
                      np.stack([xz / 2, yz / 2, zz], -1)], -2)
        e1 = np.maximum(np.linalg.eigvalsh(T)[:, -1], 0.0)
        return {int(k): float(np.percentile(e1[self.element_material == k], percentile))
                for k in np.unique(self.element_material)}

    def half_compliance(self, nodes: np.ndarray, antisymmetric: bool) -> tuple[np.ndarray, np.ndarray]:
        """``Z^s`` and ``Z^a`` (or zeros) between the dofs of half nodes ``nodes`` (``3n x 3n``, mm/N)."""
        t = time.perf_counter()
        zs = self._block(self._solver_s, self.free_s, nodes)
        self.timings["compliance_symmetric_s"] = time.perf_counter() - t
        za = np.zeros_like(zs)
        if antisymmetric and self.mirrored:
            if self._solver_a is None:
                t = time.perf_counter()
                self._solver_a = self._factor(self.free_a, "antisymmetric")
                self.timings["factor_antisymmetric_s"] = time.perf_counter() - t
            t = time.perf_counter()
            za = self._block(self._solver_a, self.free_a, nodes)
            self.timings["compliance_antisymmetric_s"] = time.perf_counter() - t
        return zs, za

    def _block(self, solver, free: np.ndarray, nodes: np.ndarray, chunk: int = 96) -> np.ndarray:
        dofs = (3 * np.asarray(nodes)[:, None] + np.arange(3)).ravel()
        pos = np.full(free.size, -1)
        pos[free] = np.arange(int(free.sum()))
        rows = pos[dofs]
        live = np.nonzero(rows >= 0)[0]
        Z = np.zeros((dofs.size, dofs.size))
        for start in range(0, live.size, chunk):
            cols = live[start:start + chunk]
            rhs = np.zeros((int(free.sum()), cols.size))
            rhs[rows[cols], np.arange(cols.size)] = 1.0
            sol = self._solve(solver, rhs, "compliance")
            Z[np.ix_(live, cols)] = sol[rows[live]]
        return 0.5 * (Z + Z.T)

    def full_compliance(self, zs: np.ndarray, za: np.ndarray, index: np.ndarray, sides: np.ndarray) -> np.ndarray:
        """``C`` (``3n x 3n``) of full-gripper candidates (half index into ``zs``'s nodes, side +-1)."""
        d = (3 * np.asarray(index)[:, None] + np.arange(3)).ravel()
        if not self.mirrored:
            return zs[np.ix_(d, d)]
        side = np.repeat(np.asarray(sides, dtype=float), 3)
        s = np.where(np.tile(np.arange(3), len(index)) == 0, side, 1.0)
        return 0.5 * np.outer(s, s) * (zs[np.ix_(d, d)] + np.outer(side, side) * za[np.ix_(d, d)])
