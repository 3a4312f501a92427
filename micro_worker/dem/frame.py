"""Boundary frame of a granular RVE and the three penalty constraints D, P, S.

After Miehe & Dettmar (CMAME 193 (2004) 225–256; IJNME 83 (2010) 1206–1236).

Construction (from a periodic packing at F = I)
-----------------------------------------------
* The cell origin is put on the centre of a load-bearing particle c (the one
  with most contacts), so that c sits on both cut lines and is the corner.
* A particle whose disk is cut by the line s₀ = 0 (or s₁ = 0) of fractional
  coordinates s = H⁻¹X is a *frame particle*; it appears as one copy on each
  side, X and X + L_a (a particle cut by both lines four times).  Interior
  particles appear once.  The framed aggregate is not periodic.
* Every geometric realization of a contact of the periodic packing by a pair
  of copies is kept, with weight 1/k for k realizations (two frame particles
  side by side on an edge touch twice, once by their "−" and once by their
  "+" copies): the framed aggregate carries exactly the packing's contacts
  and no copy is left loose.
* Under S, a frame particle carries the uniform traction only if it bears load
  and each of its copies realizes at least ``s_support_contacts`` (default 3)
  contacts; the others — rattlers, particles with fewer than two contacts, and
  copies resting on one or two contacts — keep their copies periodic (tied as
  under P).  A copy pressed onto one or two contacts by a dead traction rolls or
  slides off them and is driven through the aggregate (seen in 256-ellipse runs:
  a copy travelled three radii, no equilibrium); left free without load it would
  absorb the S constraint at no cost.  Keeping them periodic narrows the
  S-admissible motions towards P's, so the response stays between S and P
  (with every frame particle tied S is P, tested).  No copy is held kinematically:
  every copy is a degree of freedom, constrained only by the penalties and ties.
* The frame polygon runs through the frame copies along the four edges
  (bottom, right, top, left, counter-clockwise).  Opposite edges are exact
  translates, so it tiles the plane and encloses |V| = det H: |V| is the cell
  area, for every constraint.  Lumped outward area normals
  A_q = ½ (L₋ n₋ + L₊ n₊) of the adjacent polygon edges give
  Σ_q X_q ⊗ A_q = |V| 1 exactly (checked at set-up); copies that are no
  polygon vertex have A_q = 0.

Constraints (penalties; applied support forces f_q, couples m_q)
----------------------------------------------------------------
(D) Π_D = Π + ε_f/2 Σ_q |x_q − F X_q|² + ε_c/2 Σ_q (θ_q − Θ_q)²  on all frame copies.
(P) Π_P = Π + ε_f/2 Σ_ties |[[x]] − F [[X]]|² + ε_c/2 Σ_ties [[θ]]², ties between the
    copies of one frame particle; a corner copy is pinned against translation.
(S) Π_S = Π + ε_f/2 |Σ_q x_q ⊗ A_q − |V| F|²,  f_q = −ε_f [Σ_p (A_p·A_q) x_p − |V| F A_q],
    rotations free; the corner copy is pinned; ties as under P for the frame particles
    that cannot carry a traction.
Macro stress σ = 1/(2|v|) Σ_q (f_q ⊗ x_q + x_q ⊗ f_q) over the support forces
(the reactions of slaved copies included), |v| = det(F) |V|.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from micro_worker.dem.constraints import BC_CODES, Constraint, pair_weights, periodic_constraint
from micro_worker.dem.contact.kernel import contact_forces_shaped
from micro_worker.dem.neighbors import cell_widths
from micro_worker.dem.state import RVEState, rattler_mask


class FrameError(ValueError):
    """A frame cannot be built from the given packing."""


@dataclass(frozen=True, eq=False)
class Frame:
    """Geometry of a framed aggregate (arrays are over copies, nc of them).

    copy_of : (nc,) int       particle of the periodic packing each copy is
    offset : (nc, 2) int      lattice offset: X_copy = H (s + offset) with s ∈ [0, 1)²
    reference : (nc, 2)       reference centres X of the copies
    reference_rotation : (nc,) Θ
    slaved : (nc,) bool       copies of load-free frame particles (rattlers, < 2 contacts)
    loose : (nc,) bool        further copies that realize fewer than two contacts (diagnostic)
    realized : (nc,) int      contacts each copy realizes in the reference state
    frame : (M,) int          constrained copies (all copies of load-bearing frame particles)
    area_normal : (M, 2)      A_q of each frame copy (zero if not a polygon vertex)
    ties : (K, 2) int         (canonical copy, other copy) of one frame particle (P)
    pin : int                 copy held against rigid translation (P and S)
    polygon : (V,) int        copies along the frame polygon (counter-clockwise)
    volume : float            |V| = det H
    H : (2, 2)                cell matrix of the periodic packing
    """

    copy_of: np.ndarray
    offset: np.ndarray
    reference: np.ndarray
    reference_rotation: np.ndarray
    slaved: np.ndarray
    loose: np.ndarray
    frame: np.ndarray
    area_normal: np.ndarray
    ties: np.ndarray
    pin: int
    polygon: np.ndarray
    volume: float
    H: np.ndarray
    realized: np.ndarray | None = None
    reference_state: RVEState | None = None

    @property
    def n_copies(self) -> int:
        return self.copy_of.shape[0]

    def preload(self, contact) -> tuple[np.ndarray, np.ndarray]:
        """Boundary forces and couples of the periodic equilibrium, per copy.

        The reference state of the copies is the packing's equilibrium; each copy
        misses the contacts realized by its other copies, and these support forces
        f_q⁰ = −Σ (weighted contact forces on q) and couples restore its balance.
        """
        key = (contact.code, tuple(contact.array()))
        cache = self.__dict__.setdefault("_preload_cache", {})
        if key not in cache:
            cache[key] = _reference_support(self, contact)
        return cache[key]

    def periodic_ties(self, min_contacts: int) -> np.ndarray:
        """Mask over ``ties``: the frame particles kept periodic under S.

        A frame particle takes part in the uniform traction only if it bears load
        (not ``slaved``) and each of its copies realizes at least ``min_contacts``
        contacts; otherwise all its ties are kept, as under P.  A copy pressed by a
        dead traction onto one or two contacts rolls or slides off them and is driven
        through the aggregate: no equilibrium.  Keeping such particles periodic only
        shrinks the set of S-admissible motions towards P's, so the response stays
        between S and P.
        """
        weak = np.zeros(int(self.copy_of.max()) + 1, bool)
        cut = np.zeros(self.n_copies, bool)
        cut[self.frame] = True
        np.logical_or.at(
            weak, self.copy_of[cut], (self.realized[cut] < min_contacts) | self.slaved[cut]
        )
        return weak[self.copy_of[self.ties[:, 0]]]

    @property
    def n_particles(self) -> int:
        """Particles of the periodic packing the frame was cut from."""
        return int(self.copy_of.max()) + 1

    def particle_contacts(self, contact_pairs: np.ndarray) -> np.ndarray:
        """The distinct contacts (i < j) between the packing's particles that the copies'
        ``contact_pairs`` realize: a contact realized by two pairs of copies counts once, a
        copy touching a copy of the same particle (a cell narrower than two diameters) not."""
        pairs = np.sort(self.copy_of[np.asarray(contact_pairs, np.int64).reshape(-1, 2)], axis=1)
        pairs = pairs[pairs[:, 0] != pairs[:, 1]]
        return np.unique(pairs, axis=0).reshape(-1, 2)

    def copy_table(self):
        """CSR table of the copies of each particle: (start (n+1,), members (nc,))."""
        n = int(self.copy_of.max()) + 1
        order = np.argsort(self.copy_of, kind="stable")
        start = np.zeros(n + 1, np.int64)
        np.add.at(start, self.copy_of + 1, 1)
        return np.cumsum(start), order.astype(np.int64)


def frame_constraint(frame: Frame | None, params, state: RVEState) -> Constraint:
    """The :class:`~micro_worker.dem.constraints.Constraint` the kernels get for ``params``.

    ``frame`` None: the periodic cell. Otherwise the penalties are ε_f = eps_f_factor · k_n
    and ε_c = eps_c_factor · ε_f · r̄² (r̄ the mean radius); under S only the ties of the
    frame particles kept periodic (:meth:`Frame.periodic_ties`) are kept and, with
    ``s_preload``, the periodic equilibrium's boundary forces are the preload.
    """
    n = state.n_particles
    if frame is None:
        return periodic_constraint(n)
    if frame.n_copies != n:
        raise ValueError(f"frame: built for {frame.n_copies} copies, the state has {n} particles")
    boundary = params.boundary
    eps_f = boundary.eps_f_factor * params.contact.stiffness()[0]  # in units of k_n
    eps_c = boundary.eps_c_factor * eps_f * float(np.mean(state.radii)) ** 2
    frame_idx = frame.frame
    start, members = frame.copy_table()
    ties = frame.ties
    if boundary.bc == "S":
        ties = ties[frame.periodic_ties(boundary.s_support_contacts)]
    tie_jump = frame.reference[ties[:, 1]] - frame.reference[ties[:, 0]]
    if boundary.bc == "S" and boundary.s_preload:
        # copies kept periodic (``ties``) get no preload: their ties balance them as under P
        force, couple = frame.preload(params.contact)
        force = np.array(force)
        couple = np.array(couple)
        force[ties.ravel()] = 0.0
        couple[ties.ravel()] = 0.0
    else:
        force, couple = np.zeros((n, 2)), np.zeros(n)
    return Constraint(
        bc=BC_CODES[boundary.bc],
        frame_idx=frame_idx,
        frame_X=np.ascontiguousarray(frame.reference[frame_idx]),
        frame_theta=np.ascontiguousarray(frame.reference_rotation[frame_idx]),
        area_normal=np.ascontiguousarray(frame.area_normal),
        ties=np.ascontiguousarray(ties),
        tie_jump=np.ascontiguousarray(tie_jump),
        pin=int(frame.pin),
        pin_X=np.ascontiguousarray(frame.reference[frame.pin]),
        eps_f=float(eps_f),
        eps_c=float(eps_c),
        preload_force=np.ascontiguousarray(force),
        preload_couple=np.ascontiguousarray(couple),
        copy_of=frame.copy_of,
        offset=np.ascontiguousarray(frame.offset),
        copy_start=start,
        copy_members=members,
    )


def _near_lines(s, r_over_w):
    """Offsets of the copies along one direction: (0, 1) near s = 0, (−1, 0) near s = 1."""
    if s < r_over_w:
        return (0, 1)
    if 1.0 - s < r_over_w:
        return (-1, 0)
    return (0,)


def build_frame(state: RVEState, area_normals: str = "polygon") -> tuple[RVEState, Frame]:
    """Cut the framed aggregate out of a periodic packing (at F = I).

    The packing must be in periodic equilibrium at F = I with its contact list recorded, as
    :func:`~micro_worker.dem.packing.generate_packing` and a relaxation leave it; a packing
    read from a file has no contacts yet: settle it first
    (:func:`~micro_worker.dem.packing.settle_packing`).

    area_normals : "polygon" — lumped normals of the polygon through the frame
        centres (zig-zag, so A_q tilts from copy to copy); "faces" — the cell face's
        outward normal times the copy's trapezoid share of the face length, measured
        along the face.  Both satisfy Σ_q X_q ⊗ A_q = |V| 1 exactly: opposite faces
        are translates carrying equal weights.

    Returns the state of the copies (positions X, same springs on every
    realization of a contact, F = I) and the :class:`Frame`.
    """
    if not np.allclose(state.F, np.eye(2)):
        raise FrameError("build_frame: the packing must be at F = I (use its reference state)")
    H = np.asarray(state.H)
    n = state.n_particles
    pairs = state.contact_pairs
    counts = np.bincount(pairs.ravel(), minlength=n)
    if len(pairs) == 0:
        raise FrameError(
            "build_frame: the packing has no contact list (a packing read from a file has "
            "none): relax it at F = I in its periodic cell first "
            "(micro_worker.dem.packing.settle_packing, as fe2dem rve does)"
        )
    load_free = rattler_mask(state, min_contacts=2)
    if load_free.all():
        raise FrameError(
            f"build_frame: the packing has no load-bearing particles ({len(pairs)} contacts "
            f"among {n} particles, none with two after removing rattlers): it cannot carry load"
        )
    corner = int(np.argmax(np.where(load_free, -1, counts)))
    s = np.linalg.solve(H, (state.positions - state.positions[corner]).T).T
    s -= np.floor(s)
    s[corner] = 0.0
    w0, w1 = cell_widths(H)
    radii = np.asarray(state.radii)

    copy_of, offsets = [], []
    near = np.zeros((n, 2), dtype=np.int64)  # +1: cut near s=0, -1: near s=1, 0: not cut
    for i in range(n):
        o0 = _near_lines(s[i, 0], radii[i] / w0)
        o1 = _near_lines(s[i, 1], radii[i] / w1)
        near[i] = [
            (1 if o0 == (0, 1) else -1) if len(o0) == 2 else 0,
            (1 if o1 == (0, 1) else -1) if len(o1) == 2 else 0,
        ]
        for a in o0:
            for b in o1:
                copy_of.append(i)
                offsets.append((a, b))
    copy_of = np.array(copy_of, np.int64)
    offsets = np.array(offsets, np.int64)
    reference = (s[copy_of] + offsets) @ H.T
    index = {(int(i), int(o[0]), int(o[1])): k for k, (i, o) in enumerate(zip(copy_of, offsets))}
    cut = np.any(near != 0, axis=1)

    # frame polygon, counter-clockwise: bottom, right, top, left chains between the corners
    def minus(d, i):  # offset of the copy on the s_d = 0 side
        return 0 if near[i, d] == 1 else -1

    frame_particles = np.flatnonzero(cut)
    bottom = sorted((s[i, 0], index[(i, 0, minus(1, i))]) for i in frame_particles if near[i, 1])
    right = sorted((s[i, 1], index[(i, minus(0, i) + 1, 0)]) for i in frame_particles if near[i, 0])
    top = sorted(
        ((s[i, 0] if i != corner else 1.0), index[(i, 0 if i != corner else 1, minus(1, i) + 1)])
        for i in frame_particles
        if near[i, 1]
    )[::-1]
    left = sorted(
        ((s[i, 1] if i != corner else 1.0), index[(i, minus(0, i), 0 if i != corner else 1)])
        for i in frame_particles
        if near[i, 0]
    )[::-1]
    polygon = np.array([k for _, k in bottom + right + top + left], np.int64)
    if area_normals == "polygon":
        verts = reference[polygon]
        edge = np.roll(verts, -1, axis=0) - verts
        edge_normal = np.column_stack([edge[:, 1], -edge[:, 0]])  # L n, outward for CCW
        lumped = [
            (int(k), 0.5 * (a + b))
            for k, a, b in zip(polygon, edge_normal, np.roll(edge_normal, 1, axis=0))
        ]
    elif area_normals == "faces":
        lumped = []
        L0, L1 = H[:, 0], H[:, 1]
        chains = [
            (bottom, L0, index[(corner, 1, 0)]),
            (right, L1, index[(corner, 1, 1)]),
            (top, -L0, index[(corner, 0, 1)]),
            (left, -L1, index[(corner, 0, 0)]),
        ]
        for chain, direction, end in chains:
            length = float(np.linalg.norm(direction))
            outward = np.array([direction[1], -direction[0]]) / length
            # face coordinate ξ ∈ [0, |L|] from the sorting key (a fraction along the face)
            xi = (
                np.array(
                    [(key if direction @ (L0 + L1) > 0 else 1.0 - key) for key, _ in chain] + [1.0]
                )
                * length
            )
            copies = [k for _, k in chain] + [end]
            gaps = np.diff(xi)
            weights = 0.5 * (np.concatenate([gaps, [0.0]]) + np.concatenate([[0.0], gaps]))
            lumped += [(int(k), w * outward) for k, w in zip(copies, weights)]
    else:
        raise FrameError(f"area_normals: {area_normals!r} is not one of ['polygon', 'faces']")

    frame = np.flatnonzero(cut[copy_of])
    position_in_frame = {int(k): m for m, k in enumerate(frame)}
    area_normal = np.zeros((len(frame), 2))
    for k, a in lumped:
        area_normal[position_in_frame[k]] += a
    volume = float(np.linalg.det(H))
    moment = reference[frame].T @ area_normal
    if not np.allclose(moment, volume * np.eye(2), rtol=0, atol=1e-9 * volume):
        raise FrameError(f"frame polygon check failed: Σ X⊗A = {moment.tolist()}, |V| = {volume}")

    history = _realized_history(state, copy_of, offsets, s)
    # load-free frame particles (rattlers, < 2 contacts) and the contacts each copy realizes:
    # they decide which frame particles stay periodic under S (Frame.periodic_ties)
    realized = (
        np.bincount(history["contact_pairs"].ravel(), minlength=len(copy_of))
        if history
        else np.zeros(len(copy_of), np.int64)
    )
    slaved = cut[copy_of] & load_free[copy_of]
    loose = cut[copy_of] & ~slaved & (realized < 2)
    copies_of = {}
    for k in np.flatnonzero(cut[copy_of]):
        copies_of.setdefault(int(copy_of[k]), []).append(int(k))
    ties = [(members[0], other) for members in copies_of.values() for other in members[1:]]
    ties = np.array(ties, np.int64).reshape(-1, 2)
    bearing_copies = [k for k in copies_of.get(corner, []) if not (slaved[k] or loose[k])]
    pin_candidates = bearing_copies or [
        k for ks in copies_of.values() for k in ks if not (slaved[k] or loose[k])
    ]
    if not pin_candidates:
        raise FrameError("build_frame: no load-bearing frame copy to pin")
    frame_obj = Frame(
        copy_of=copy_of,
        offset=offsets,
        reference=reference,
        reference_rotation=np.asarray(state.rotations)[copy_of].copy(),
        slaved=slaved,
        loose=loose,
        frame=frame,
        area_normal=area_normal,
        ties=ties,
        pin=pin_candidates[0],
        polygon=polygon,
        volume=volume,
        H=H.copy(),
        realized=realized,
    )
    framed = RVEState(
        positions=reference,
        rotations=frame_obj.reference_rotation,
        radii=radii[copy_of],
        semi_minor=np.asarray(state.semi_minor)[copy_of],
        masses=np.asarray(state.masses)[copy_of],
        inertias=np.asarray(state.inertias)[copy_of],
        H=H,
        F=np.eye(2),
        **history,
    )
    object.__setattr__(frame_obj, "reference_state", framed)
    return framed, frame_obj


def _reference_support(frame: Frame, contact):
    """−(weighted net contact force, couple) on every copy in the reference state."""

    state = frame.reference_state
    n = state.n_particles
    pairs = state.contact_pairs
    pi = np.ascontiguousarray(pairs[:, 0])
    pj = np.ascontiguousarray(pairs[:, 1])
    start, members = frame.copy_table()
    weight = np.ones(len(pi))
    pair_weights(pi, pj, frame.copy_of, np.ascontiguousarray(frame.offset), start, members, weight)
    force = np.zeros((n, 2))
    torque = np.zeros(n)
    theta = np.array(state.rotations)
    contact_forces_shaped(
        np.ascontiguousarray(state.positions),
        theta,
        theta,
        np.asarray(state.radii),
        np.asarray(state.semi_minor),
        pi,
        pj,
        np.zeros((len(pi), 2)),
        np.array(state.contact_spring),
        np.array(state.contact_normal),
        np.array(state.contact_offset),
        np.ones(len(pi), np.bool_),
        contact.code,
        contact.array(),
        force,
        torque,
        np.zeros((2, 2)),
        weight,
    )
    return -force, -torque


def _realized_history(state, copy_of, offset, s):
    """Contact history of the copies: each realization of a contact gets its spring."""
    order = np.argsort(copy_of, kind="stable")
    start = np.searchsorted(copy_of[order], np.arange(state.n_particles + 1))
    members = order
    out_pairs, out_spring, out_normal, out_offset = [], [], [], []
    for (i, j), spring, normal, off in zip(
        state.contact_pairs, state.contact_spring, state.contact_normal, state.contact_offset
    ):
        d = s[j] - s[i]
        image = -np.round(d)  # minimum image of j seen from i, in lattice units
        for a in members[start[i] : start[i + 1]]:
            for b in members[start[j] : start[j + 1]]:
                if np.array_equal(offset[b] - offset[a], image.astype(np.int64)):
                    key = (min(a, b), max(a, b))
                    sign = 1.0 if a < b else -1.0  # the normal points from the lower index
                    out_pairs.append(key)
                    out_spring.append(spring)
                    out_normal.append(sign * normal)
                    out_offset.append(off)  # d·t is unchanged when i and j swap
    if not out_pairs:
        return {}
    order = np.lexsort((np.array(out_pairs)[:, 1], np.array(out_pairs)[:, 0]))
    return {
        "contact_pairs": np.array(out_pairs, np.int64)[order],
        "contact_spring": np.array(out_spring)[order] * 1.0,
        "contact_normal": np.array(out_normal)[order],
        "contact_offset": np.array(out_offset)[order],
    }
