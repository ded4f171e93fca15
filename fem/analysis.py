"""One analysis of a multi-material design: Darcy pressure, elasticity, adjoints.

For design variables ``x`` (shape ``(m, nel)``, one row per material
variable) the analysis computes, in order:

1. filtered variables ``r = H x`` (:mod:`fem.physics.filters`);
2. if the scene has a Darcy model: ``A(r_1) p = 0`` with prescribed
   pressures, the loads ``F = -T p`` and the energy loss ``EL = p^T A p``;
3. the moduli ``E(r)`` (:mod:`fem.physics.materials`) and ``K(E) u = F + f_ext``
   on the free dofs;
4. functions of the state: ``SE = u^T K u`` (mJ), the output displacement
   ``D = l^T u`` (mm; ``l`` averages the output nodes' displacement along
   the output direction), ``EL`` and the volume fractions ``mean(r_k)``;
5. their gradients with respect to ``x``, by the adjoint method with the
   design-dependent load terms (docs/method.md, section 8):

.. math::

    K\\lambda_u = -\\partial f/\\partial u,\\qquad
    A_{ff}\\lambda_p = -T_{:,f}^T\\lambda_u,\\qquad
    \\frac{df}{dr} = \\frac{\\partial f}{\\partial r}
        + \\lambda_u^T \\frac{\\partial K}{\\partial r} u
        + \\lambda_p^T \\frac{\\partial A}{\\partial r} p

``SE`` needs no extra elastic solve (``lambda_u = -2u``); ``D`` needs
``K w = l`` (``lambda_u = -w``), solved with the forward problem as a second
right-hand side of the same factor; both pressure adjoints share one
pressure factor; ``EL`` is self-adjoint (``lambda_p = 0``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from fem.errors import FemError
from fem.physics.assembly import assemble_coo
from fem.physics.darcy import ENERGY_LOSS_W_PER_MODEL_UNIT, coupling_matrix, element_quadratic
from fem.physics.elements import ElementMatrices
from fem.physics.filters import DensityFilter
from fem.physics.stencil import grid_assembler
from fem.scene import COMPONENTS, Scene
from fem.solve import GridDofs, SolveInfo, make_solver, rigid_body_modes

#: Names of the functions whose gradients :meth:`Model.evaluate` can return.
FUNCTIONS = ("strain_energy", "output_displacement", "energy_loss", "volume")


@dataclass
class Evaluation:
    """Values, gradients and diagnostics of one analysis.

    Attributes
    ----------
    strain_energy_mJ : float
        ``SE = u^T K u``, the output spring's share included (see ``spring_energy_mJ``).
    output_displacement_mm : float
        ``D = l^T u`` (nan when the scene has no output edge).
    energy_loss : float
        ``EL = p^T A p`` in the Darcy model's units (0 without Darcy); :attr:`energy_loss_W` in watts.
    volume_fractions : array, shape (m,)
        ``mean(r_k)`` of the filtered variables.
    gradients : dict
        ``name -> array (m, nel)`` with respect to the design variables.
    solves : list of dict
        Diagnostics of every linear solve (:class:`fem.solve.SolveInfo`).
    converged : bool
        False when a solve missed its tolerance or a value is not finite.
    reason : str
        Why not converged.
    u, p, r, E : arrays
        Displacements (all dofs), pressures (all nodes, empty without Darcy),
        filtered variables and element moduli.
    seconds : float
        Wall time of the analysis.
    spring_energy_mJ : float
        The output spring's share of ``SE``: ``sum_n (k / n_out) (d . u_n)^2`` over the output nodes ``n``
        (``k`` the spring constant, ``d`` the output direction); 0 without a spring.
    """

    strain_energy_mJ: float
    output_displacement_mm: float
    energy_loss: float
    volume_fractions: np.ndarray
    gradients: dict[str, np.ndarray]
    solves: list[dict]
    converged: bool
    reason: str
    u: np.ndarray = field(repr=False)
    p: np.ndarray = field(repr=False)
    r: np.ndarray = field(repr=False)
    E: np.ndarray = field(repr=False)
    seconds: float = 0.0
    spring_energy_mJ: float = 0.0

    @property
    def structural_strain_energy_mJ(self) -> float:
        """``SE`` without the output spring's share: the strain energy of the structure alone."""
        return self.strain_energy_mJ - self.spring_energy_mJ

    @property
    def energy_loss_W(self) -> float:
        """``EL`` in watts (:data:`fem.physics.darcy.ENERGY_LOSS_W_PER_MODEL_UNIT`)."""
        return self.energy_loss * ENERGY_LOSS_W_PER_MODEL_UNIT

    def summary(self) -> dict:
        """JSON-ready values with units in the names."""
        return {
            "strain_energy": self.strain_energy_mJ,
            "strain_energy_mJ": self.strain_energy_mJ,
            "structural_strain_energy_mJ": self.structural_strain_energy_mJ,
            "spring_energy_mJ": self.spring_energy_mJ,
            "output_displacement_mm": self.output_displacement_mm,
            "energy_loss": self.energy_loss,
            "energy_loss_W": self.energy_loss_W,
            "volume_fractions": [float(v) for v in self.volume_fractions],
            "converged": self.converged,
            "reason": self.reason,
            "seconds": self.seconds,
            "solves": self.solves,
        }


class _CooAssembler:
    """The naive assembly (COO to CSR, then slicing) behind the assembler interface."""

    def __init__(self, element_dofs, n_dofs, free, element_matrices) -> None:
        self.args = (element_dofs, n_dofs, np.asarray(free, dtype=bool))
        self.mats = element_matrices
        self.free_dofs = np.nonzero(free)[0]
        self.n_free = self.free_dofs.size

    def assemble(self, *coefficients):
        out = None
        for k, c in zip(self.mats, coefficients, strict=True):
            m = assemble_coo(*self.args, k, c)
            out = m if out is None else out + m
        return out


class Model:
    """Everything precomputed for repeated analyses of one scene.

    Parameters
    ----------
    scene : Scene
        The validated scene.
    naive : bool
        Use the slow reference path: COO assembly and a fresh solver for
        every solve, one right-hand side at a time (for benchmarks and tests).
    elastic_solver, pressure_solver : option, optional
        Override the scene's solver options (``'direct'``, ``('amg', {...})``).
    """

    def __init__(self, scene: Scene, naive: bool = False, elastic_solver=None, pressure_solver=None) -> None:
        self.scene = scene
        self.naive = naive
        g = self.grid = scene.grid
        self.dim = g.dim
        self.m = scene.n_materials
        self.interp = scene.interpolation
        self.elements = ElementMatrices(g.h, scene.poisson, scene.formulation, scene.thickness_mm)
        self.filter = DensityFilter(g, scene.filter_radius_mm)
        self._build_boundary_conditions()
        if naive:
            self.elastic_assembler = _CooAssembler(g.element_dofs, g.n_dofs, self.free_u, [self.elements.stiffness])
        else:
            self.elastic_assembler = grid_assembler(g.shape, g.dim, g.element_dofs, g.n_dofs, self.free_u,
                                                    [self.elements.stiffness])
        self._elastic_option = elastic_solver if elastic_solver is not None else scene.elastic_solver
        modes = rigid_body_modes(g.node_coords)[self.free_u]
        self._modes = modes
        self._grid_dofs = {"elastic": GridDofs(g.shape, g.dim, self.free_u)}
        self.elastic_solver = make_solver(self._elastic_option, modes, "elasticity.solver", self._grid_dofs["elastic"])
        self.darcy = scene.darcy
        if self.darcy is not None:
            terms = [self.elements.conductance, self.elements.drainage]
            self.pressure_assembler = (_CooAssembler(g.element_nodes, g.n_nodes, self.free_p, terms) if naive else
                                       grid_assembler(g.shape, 1, g.element_nodes, g.n_nodes, self.free_p, terms))
            self._pressure_option = pressure_solver if pressure_solver is not None else scene.pressure_solver
            self._grid_dofs["pressure"] = GridDofs(g.shape, 1, self.free_p)
            self.pressure_solver = make_solver(self._pressure_option, None, "darcy.solver", self._grid_dofs["pressure"])
            self.T = coupling_matrix(g.element_dofs, g.element_nodes, g.n_dofs, g.n_nodes, self.elements.coupling)
        self._last_u: np.ndarray | None = None
        self._last_w: np.ndarray | None = None  # the output adjoint, the warm start of the next one
        self._spring = self._output_spring()
        self._spring_slots: np.ndarray | None = None

    # --- set-up -----------------------------------------------------------------
    def _build_boundary_conditions(self) -> None:
        g, s = self.grid, self.scene
        comps = COMPONENTS[self.dim]
        fixed = np.zeros(g.n_dofs, dtype=bool)
        for sup in s.supports:
            nodes = sup.where.nodes(g)
            for c in sup.components:
                fixed[self.dim * nodes + comps.index(c)] = True
        from fem.mesh.selectors import Face

        for face in s.symmetry:
            nodes = Face(face).nodes(g)
            fixed[self.dim * nodes + comps.index(face[0])] = True
        self.free_u = ~fixed
        self._check_rigid_body_modes(fixed)
        self.f_ext = np.zeros(g.n_dofs)
        for load in s.loads:
            nodes = load.where.nodes(g)
            for c, f in enumerate(load.force_N):
                self.f_ext[self.dim * nodes + c] += f
        self.l_out = np.zeros(g.n_dofs)
        self.spring = np.zeros(g.n_dofs)  # the output spring, as a (rank-one per node) stiffness
        if s.output is not None:
            nodes = s.output.where.nodes(g)
            for c, d in enumerate(s.output.direction):
                self.l_out[self.dim * nodes + c] = d / nodes.size
            self._spring_nodes = nodes
            self._spring_k = s.output.spring_N_per_mm / nodes.size
        self.p_bar = np.zeros(g.n_nodes)
        prescribed = np.zeros(g.n_nodes, dtype=bool)
        for cond in s.pressures:  # later entries win where they share nodes
            nodes = cond.where.nodes(g)
            self.p_bar[nodes] = cond.value_MPa
            prescribed[nodes] = True
        self.free_p = ~prescribed
        if s.darcy is not None and not self.free_p.any():
            raise FemError("pressure: every node is prescribed, so the Darcy solve has nothing to solve")

    def _check_rigid_body_modes(self, fixed: np.ndarray) -> None:
        """Refuse supports that leave a rigid-body motion free (K would be singular).

        The rigid-body modes restricted to the fixed dofs (and the output
        spring's direction, when there is one) must have full rank.
        """
        g, s = self.grid, self.scene
        modes = rigid_body_modes(g.node_coords)
        rows = [modes[fixed]]
        if s.output is not None and s.output.spring_N_per_mm > 0:
            nodes = s.output.where.nodes(g)
            d = np.asarray(s.output.direction)
            rows.append(sum(d[c] * modes[self.dim * nodes + c] for c in range(self.dim)))
        m = np.vstack(rows)
        scale = np.abs(m).max() if m.size else 1.0
        sv, vt = (np.linalg.svd(m / scale, full_matrices=True)[1:]) if m.shape[0] else (np.zeros(0), np.eye(m.shape[1]))
        free = vt[np.concatenate([sv, np.zeros(m.shape[1] - sv.size)]) < 1e-9]
        if free.shape[0]:
            names = (["translation x", "translation z", "rotation in x-z"] if self.dim == 2 else
                     ["translation x", "translation y", "translation z", "rotation about z", "rotation about x",
                      "rotation about y"])
            motions = sorted({names[int(np.argmax(np.abs(v)))] for v in free})
            raise FemError(f"supports: the [[supports]] and symmetry planes leave {free.shape[0]} rigid-body "
                           f"motion(s) free ({', '.join(motions)}), so the structure can move without strain; "
                           "fix more components (e.g. components = ['x', 'y', 'z'] on a face)")

    def _output_spring(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The output spring ``k n n^T`` per output node (``n`` the output direction), as free-dof triplets."""
        s = self.scene
        if s.output is None or s.output.spring_N_per_mm == 0.0:
            return None
        free_index = np.full(self.grid.n_dofs, -1)
        free_index[self.free_u] = np.arange(int(self.free_u.sum()))
        d = np.asarray(s.output.direction)
        rows, cols, vals = [], [], []
        for node in self._spring_nodes:
            dofs = free_index[self.dim * node + np.arange(self.dim)]
            for a in range(self.dim):
                for b in range(self.dim):
                    if dofs[a] >= 0 and dofs[b] >= 0 and d[a] * d[b] != 0:
                        rows.append(dofs[a])
                        cols.append(dofs[b])
                        vals.append(self._spring_k * d[a] * d[b])
        return np.array(rows, dtype=np.int64), np.array(cols, dtype=np.int64), np.array(vals)

    def _add_spring(self, K):
        """Add the output spring to ``K`` in place, inside its sparsity pattern (same node, so always present)."""
        rows, cols, vals = self._spring
        if self.naive:
            import scipy.sparse as sp

            return (K + sp.csr_matrix((vals, (rows, cols)), shape=K.shape)).tocsr()
        if self._spring_slots is None:
            slots = []
            for r, c in zip(rows, cols, strict=True):
                lo, hi = K.indptr[r], K.indptr[r + 1]
                slots.append(lo + int(np.searchsorted(K.indices[lo:hi], c)))
            self._spring_slots = np.array(slots)
        np.add.at(K.data, self._spring_slots, vals)
        return K

    # --- helpers ------------------------------------------------------------------
    def solver_state(self) -> tuple[dict, np.ndarray]:
        """What the next analysis depends on besides the design: the solvers' adaptive state (JSON-able) and the
        warm starts of an iterative (multigrid, float32-refined) elastic solve: the last displacement, shape
        ``(n_free,)``, or with the last output adjoint ``(n_free, 2)`` (empty when none)."""
        state = {"elastic": self.elastic_solver.state_dict(),
                 "pressure": self.pressure_solver.state_dict() if self.darcy is not None else {}}
        if self._last_u is None:
            return state, np.zeros(0)
        starts = self._last_u if self._last_w is None else np.stack([self._last_u, self._last_w], axis=1)
        return state, starts.copy()

    def load_solver_state(self, state: dict, last_u: np.ndarray) -> None:
        """Restore :meth:`solver_state`, so that a resumed run solves exactly as the uninterrupted one would."""
        self.elastic_solver.load_state_dict(state.get("elastic", {}))
        if self.darcy is not None:
            self.pressure_solver.load_state_dict(state.get("pressure", {}))
        n_free = int(self.free_u.sum())
        if last_u.size and last_u.shape not in ((n_free,), (n_free, 2)):
            raise FemError(f"a checkpoint's warm start has shape {last_u.shape}, the scene has {n_free} free dofs")
        self._last_u = self._last_w = None
        if last_u.size:
            self._last_u = (last_u if last_u.ndim == 1 else last_u[:, 0]).copy()
            self._last_w = None if last_u.ndim == 1 else last_u[:, 1].copy()

    def check_design(self, x: np.ndarray, field_name: str = "design") -> np.ndarray:
        """Validate and flatten a design to shape ``(m, nel)``."""
        x = np.asarray(x, dtype=float)
        g = self.grid
        if x.shape == (self.m, *g.shape):
            x = np.stack([g.to_flat(xi) for xi in x])
        if x.shape == (g.n_elements,) and self.m == 1:
            x = x[None, :]
        if x.shape != (self.m, g.n_elements):
            raise FemError(f"{field_name} has shape {x.shape}; this scene needs {(self.m, *g.shape)} "
                           f"(one field per material, grid {g.shape}) or {(self.m, g.n_elements)}")
        if not np.all(np.isfinite(x)):
            raise FemError(f"{field_name} has {int(np.sum(~np.isfinite(x)))} values that are not finite")
        if x.min() < 0 or x.max() > 1:
            raise FemError(f"{field_name} values must lie in [0, 1]; got range [{x.min():.3g}, {x.max():.3g}]")
        return x

    def _solve(self, which: str, A, rhs: np.ndarray, x0=None, new_matrix: bool = True
               ) -> tuple[np.ndarray, list[SolveInfo]]:
        """Solve ``A X = rhs`` (columns of rhs).

        The model's backend factorises (or sets up) only when ``new_matrix``;
        the naive path builds a fresh solver for every column.
        """
        if not self.naive:
            solver = self.elastic_solver if which == "elastic" else self.pressure_solver
            if new_matrix:
                solver.prepare(A)
            x, info = solver.solve(rhs, x0)
            return x, [info]
        option = self._elastic_option if which == "elastic" else self._pressure_option
        cols = rhs[:, None] if rhs.ndim == 1 else rhs
        xs, infos = [], []
        for j in range(cols.shape[1]):
            solver = make_solver(option, self._modes if which == "elastic" else None, grid_dofs=self._grid_dofs[which])
            solver.prepare(A)
            xj, info = solver.solve(cols[:, j])
            xs.append(xj)
            infos.append(info)
        x = np.stack(xs, axis=1)
        return (x[:, 0] if rhs.ndim == 1 else x), infos

    # --- the analysis -----------------------------------------------------------
    def evaluate(self, x: np.ndarray, gradients: tuple[str, ...] = FUNCTIONS) -> Evaluation:
        """Analyse design ``x`` and return values and the requested gradients."""
        t0 = time.perf_counter()
        unknown = sorted(set(gradients) - set(FUNCTIONS))
        if unknown:
            raise FemError(f"unknown gradient(s) {unknown}; choose from {FUNCTIONS}")
        x = self.check_design(x)
        g, em = self.grid, self.elements
        want_d = "output_displacement" in gradients and self.scene.output is not None
        r = self.filter.apply(x)  # a convex combination: stays in [0, 1]
        E, dE = self.interp.modulus_and_gradient(r)
        infos: list[SolveInfo] = []

        # Darcy pressure and loads
        f = self.f_ext.copy()
        p = np.zeros(0)
        energy_loss = 0.0
        if self.darcy is not None:
            kc, dc, dkc, ddc = self.darcy.coefficients(r[0])
            p, A, info = self._pressure(kc, dc)
            infos += info
            f = f - self.T @ p
            pe = p[g.element_nodes]
            el_kp = element_quadratic(np.ones(g.n_elements), pe, pe, em.conductance)
            el_kd = element_quadratic(np.ones(g.n_elements), pe, pe, em.drainage)
            energy_loss = float(kc @ el_kp + dc @ el_kd)

        # elasticity: forward and (if needed) the output adjoint in one factor; the last matrix and what the solver
        # built from it go first, so that two of them never share the memory (1.1 GB at 1 mm)
        self.elastic_solver.release()
        K = self.elastic_assembler.assemble(E)
        if self._spring is not None:
            K = self._add_spring(K)
        free = self.free_u
        rhs = f[free] if not want_d else np.stack([f[free], self.l_out[free]], axis=1)
        x0 = None
        if self._last_u is not None:
            w0 = self._last_w if self._last_w is not None else np.zeros(free.sum())
            x0 = self._last_u if not want_d else np.stack([self._last_u, w0], axis=1)
        sol, info = self._solve("elastic", K, rhs, x0)
        infos += info
        u = np.zeros(g.n_dofs)
        u[free] = sol if not want_d else sol[:, 0]
        self._last_u = u[free].copy()
        w = None
        if want_d:
            w = np.zeros(g.n_dofs)
            w[free] = sol[:, 1]
            self._last_w = sol[:, 1].copy()

        se = float(u[free] @ (K @ u[free]))
        spring_energy = 0.0
        if self._spring is not None:
            rows, cols, vals = self._spring
            spring_energy = float(np.sum(vals * u[free][rows] * u[free][cols]))
        disp = float(self.l_out @ u) if self.scene.output is not None else float("nan")
        vol = r.mean(axis=1)
        grads: dict[str, np.ndarray] = {}
        ue = u[g.element_dofs]

        # adjoint pressure solves, batched
        lam_p = {}
        if self.darcy is not None:
            wanted = [name for name in ("strain_energy", "output_displacement") if name in gradients]
            if "output_displacement" in wanted and not want_d:
                wanted.remove("output_displacement")
            if wanted:
                cols = {"strain_energy": 2.0 * u, "output_displacement": w}  # -lambda_u
                rhs_p = np.stack([(self.T.T @ cols[n])[self.free_p] for n in wanted], axis=1)  # a CSC view, no copy
                sol_p, info = self._solve("pressure", A, rhs_p, new_matrix=False)
                infos += info
                for j, n in enumerate(wanted):
                    lp = np.zeros(g.n_nodes)
                    lp[self.free_p] = sol_p[:, j]
                    lam_p[n] = lp

        def pressure_term(name: str) -> np.ndarray:
            le = lam_p[name][g.element_nodes]
            return element_quadratic(dkc, le, pe, em.conductance) + element_quadratic(ddc, le, pe, em.drainage)

        if "strain_energy" in gradients:
            d = -dE * element_quadratic(np.ones(g.n_elements), ue, ue, em.stiffness)[None, :]
            if self.darcy is not None:
                d[0] += pressure_term("strain_energy")
            grads["strain_energy"] = d
        if "output_displacement" in gradients:
            if want_d:
                we = w[g.element_dofs]
                d = -dE * element_quadratic(np.ones(g.n_elements), we, ue, em.stiffness)[None, :]
                if self.darcy is not None:
                    d[0] += pressure_term("output_displacement")
            else:
                d = np.zeros_like(r)
            grads["output_displacement"] = d
        if "energy_loss" in gradients:
            d = np.zeros_like(r)
            if self.darcy is not None:
                d[0] = dkc * el_kp + ddc * el_kd
            grads["energy_loss"] = d
        if "volume" in gradients:
            grads["volume"] = np.full_like(r, 1.0 / g.n_elements)
        grads = {k: self.filter.apply_transpose(v) for k, v in grads.items()}

        bad = [i.reason for i in infos if not i.converged]
        values = np.array([se, energy_loss, *vol] + ([disp] if self.scene.output is not None else []))
        if not np.all(np.isfinite(values)):
            bad.append("a function value is not finite")
        return Evaluation(
            strain_energy_mJ=se, output_displacement_mm=disp, energy_loss=energy_loss, volume_fractions=vol,
            gradients=grads, solves=[i.as_dict() for i in infos], converged=not bad, reason="; ".join(bad),
            u=u, p=p, r=r, E=E, seconds=time.perf_counter() - t0, spring_energy_mJ=spring_energy,
        )

    def _pressure(self, kc: np.ndarray, dc: np.ndarray):
        """Solve ``A(r) p = 0`` with the prescribed pressures; returns ``p`` (all nodes), ``A_ff``, solve infos."""
        A = self.pressure_assembler.assemble(kc, dc)
        resid = self._element_apply(self.p_bar[self.grid.element_nodes], kc, dc)  # A_full p_bar
        p_free, info = self._solve("pressure", A, -resid[self.free_p])
        p = self.p_bar.copy()
        p[self.free_p] = p_free
        return p, A, info

    def energy_loss(self, x: np.ndarray) -> float:
        """``EL = p^T A p`` of a design, from the Darcy solve alone (0 without Darcy)."""
        if self.darcy is None:
            return 0.0
        r = self.filter.apply(self.check_design(x))
        kc, dc, _, _ = self.darcy.coefficients(r[0])
        p, _, _ = self._pressure(kc, dc)
        pe = p[self.grid.element_nodes]
        em = self.elements
        return float(element_quadratic(kc, pe, pe, em.conductance).sum()
                     + element_quadratic(dc, pe, pe, em.drainage).sum())

    def _element_apply(self, pe: np.ndarray, kc: np.ndarray, dc: np.ndarray) -> np.ndarray:
        """``A p`` for a nodal field gathered per element, scattered back to nodes."""
        em, g = self.elements, self.grid
        ye = kc[:, None] * (pe @ em.conductance) + dc[:, None] * (pe @ em.drainage)
        return np.bincount(g.element_nodes.ravel(), weights=ye.ravel(), minlength=g.n_nodes)
