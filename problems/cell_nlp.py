"""The cell's constraints (problems/pose_constraints.py) as smooth CasADi inequalities g(q) >= 0 for the design NLP.

coal's exact distances are not CasADi expressions (and are not smooth where the closest features change), so the
NLP sees a smooth approximation and the exact check stays the final word (solvers/pose_search.repair).

Collision. Every robot geometry of the exact checker (its links' meshes or primitives and the tool capsule) is
covered, once, by spheres fixed in its pinocchio joint's frame (``bodies``):
- a mesh: points of its surface, every surface point within s / sqrt(3) of one of them (``surface_points``, s = 5 mm),
  cut into slabs <= 50 mm wide along their first principal axis; one sphere per slab, centred at the middle of the
  slab's bounding box, its radius the largest distance of a slab point plus s / sqrt(3) (``sphere_cover``): the
  spheres contain the mesh's surface, so a body they do not reach is outside the mesh's closed surface;
- a primitive (box, capsule, cylinder, sphere): the capsule that contains it (``enclosing_capsule``: axis by PCA of
  its vertices, radius r the largest distance of a vertex from the axis segment, the ends pulled in while the caps
  still hold every vertex; a capsule is convex), covered by k spheres evenly spaced on the segment (spacing h, ends
  included) of radius R = sqrt(r^2 + h^2 / 4) (a point within r of the segment is within R of a centre), k the
  smallest with R - r <= `inflation_m` (``sphere_chain``).
Why spheres rather than the capsule-capsule distance: the segment-segment distance has clamps (its gradient jumps
where the closest points reach an end), a sphere pair's distance is smooth. For every two spheres i of a and j of b
of a checked pair (a, b), with c = the clearance,

    g_k = (|x_i - x_j|^2 - (R_i + R_j + c)^2) / (2 (R_i + R_j + c)),

smooth (no square root), equal to |x_i - x_j| - R_i - R_j - c to first order at the boundary, and g_k >= 0 exactly
when the spheres are c apart. The pair's ONE row is the soft minimum of its g_k (``softmin``, t = 2 mm, a lower
bound of min_k g_k), so row >= 0 implies every g_k >= 0 and, the spheres containing the geometry, coal's distance
>= c (sphere distance <= mesh distance). ``loosen`` then shifts each g_k by the smallest value it takes over the
allowed reference poses where that is negative (spheres that cannot follow a flat link base over the table, say,
would forbid allowed poses): loosened rows are no longer conservative (``loosened`` says how many sphere pairs, by how
much at most; UR5 in the README's cell: 94 of 436, at most 54 mm), and the exact check and the repair catch what
they let through.
Obstacles, per sphere (centre x, radius R) of a moved geometry:
- table (the half-space z <= h):  g = x_z - h - R - c  (exact for the sphere);
- sphere obstacle (centre o, radius rho):  as a sphere pair;
- box (centre o, rotation B, half sides e):  u = |B'(x - o)|_d - e with |t|_d = sqrt(t^2 + d^2) - d <= |t|
  (smooth at 0, d = 1 mm); s(u) = (u + sqrt(u^2 + eps^2)) / 2 >= max(u, 0) (smooth, eps = 1 mm); the distance
  from the box is |max(u, 0)| >= |s(u)| - sqrt(3) eps / 2, so  g = |s(u)| - sqrt(3) eps / 2 - R - c >= 0  implies the
  sphere is c away from the box (inside the box g < 0).

The positions come from the URDF's pinocchio model in CasADi (models.chain.tree_placements: the product of the joint
placements and the joint motions exp(S q) of each 1-dof revolute or prismatic joint; the joints outside the chain at
their neutral values), the same kinematics coal's check uses.

Visibility. With p(q) the measured point in the world (the chain's kinematics at the nominal parameters, the base
placed in the URDF's world as the exact test does), c(q) and a(q) the sensor's origin and axis (fixed in the world
or on a link), v = p - c, |v|_t = sqrt(|v|^2 + t^2) (t = 1e-6 m) and n(q) the marker's normal in the world:

    (|v|^2 - d_min^2) / (2 d_min) >= 0        (if d_min > 0)        (d_max^2 - |v|^2) / (2 d_max) >= 0
    a.v - cos(half_angle) |v|_t >= 0                                   (if half_angle < 180 deg)
    -n.v - cos(max_view_angle) |v|_t >= 0                              (if a marker normal is given)

in metres: the exact tests (Visibility.visible) multiplied by |v| or rewritten without square roots.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .pose_constraints import PoseConstraintError

INFLATION_M = 0.005  # the largest radius a sphere chain adds to its capsule (primitives)
SURFACE_SPACING_M = 0.005  # the spacing of a mesh's surface points (they are spacing / sqrt(3) from the surface)
SLAB_M = 0.05  # the largest slab width of a mesh's sphere cover
BOX_SMOOTHING_M = 1e-3  # d and eps of the box distance
# the NLP's rows are g >= ROW_MARGIN_M (``bound``): Ipopt ends on active rows within its tolerance (1e-8 below them,
# more at an acceptable point), and the exact tests have none (an optimum at the viewing-angle limit, 1e-8 past it,
# is not visible)
ROW_MARGIN_M = 1e-5
SOFTMIN_M = 0.002  # the temperature of the soft minimum over a pair's sphere pairs (one NLP row per checked pair)


def placements(chain, q) -> list:
    """oMi of every joint of the chain's pinocchio model (models.chain.tree_placements), the joint-type error
    pointing to --no-cell-nlp."""
    from kinecal.models.chain import tree_placements
    from kinecal.models.skeleton import ChainError

    try:
        return tree_placements(chain, q)
    except ChainError as e:
        raise PoseConstraintError(f"{e} (the NLP's collision constraints need revolute or prismatic joints; "
                                  f"--no-cell-nlp: the exact check and the repair only)") from None


# -- capsules and sphere chains -------------------------------------------------------------------------------------
def _points(obj):
    """(points, None): a mesh's surface points in its joint's frame (``surface_points``), or (None, (a, b, r)): the
    capsule that contains a primitive (box, capsule, cylinder, sphere)."""
    import coal

    g, M = obj.geometry, obj.placement
    R, t = M.rotation, M.translation
    if isinstance(g, (coal.Capsule, coal.Cylinder)):  # a cylinder is inside the capsule of its axis and radius
        return None, (t - g.halfLength * R[:, 2], t + g.halfLength * R[:, 2], float(g.radius))
    if isinstance(g, coal.Sphere):
        return None, (t, t, float(g.radius))
    if isinstance(g, coal.Box):
        h = np.asarray(g.halfSide, float)
        V = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * h
        return None, enclosing_capsule(V @ R.T + t)
    if hasattr(g, "vertices") and hasattr(g, "tri_indices") and g.num_tris:
        V = np.asarray(g.vertices(), float)
        T = np.array([[g.tri_indices(i)[k] for k in range(3)] for i in range(g.num_tris)], int)
        return surface_points(V, T) @ R.T + t, None
    else:
        raise PoseConstraintError(f"geometry '{obj.name}': a {type(g).__name__} cannot be enclosed in a capsule "
                                  f"for the NLP's collision constraints")

def surface_points(V, T, spacing_m=SURFACE_SPACING_M) -> np.ndarray:
    """Points of a triangle mesh (vertices V, triangles T) such that every point of every triangle is within
    spacing_m / sqrt(3) of one of them: each triangle's barycentric grid of m = ceil(longest edge / spacing_m)
    steps per edge cuts it into m^2 triangles similar to it (edges <= spacing_m), and a point of a triangle is
    within (longest edge) / sqrt(3) of a corner (the circumradius of an acute triangle; less for an obtuse one)."""
    out = [V]
    A, B, C = V[T[:, 0]], V[T[:, 1]], V[T[:, 2]]
    L = np.max([np.linalg.norm(B - A, axis=1), np.linalg.norm(C - B, axis=1), np.linalg.norm(A - C, axis=1)], axis=0)
    m = np.maximum(1, np.ceil(L / spacing_m).astype(int))
    for mm in np.unique(m[m > 1]):
        idx = np.flatnonzero(m == mm)
        ij = np.array([(i, j) for i in range(mm + 1) for j in range(mm + 1 - i)], float) / mm
        w = np.column_stack([1 - ij.sum(axis=1), ij])  # barycentric weights of the grid
        out.append(np.einsum("gk,tkd->tgd", w, np.stack([A[idx], B[idx], C[idx]], axis=1)).reshape(-1, 3))
    return np.vstack(out)


def sphere_cover(P, margin_m, slab_m=SLAB_M) -> tuple:
    """(centres k x 3, radii k): spheres whose union contains the points P enlarged by margin_m: P cut into slabs
    of width <= slab_m along its first principal axis, one sphere per non-empty slab, centred at the middle of the
    slab's bounding box, its radius the largest distance of a slab point plus the margin."""
    c = P.mean(axis=0)
    u = np.linalg.svd(P - c, full_matrices=False)[2][0]
    t = (P - c) @ u
    k = max(1, int(math.ceil((t.max() - t.min()) / slab_m)))
    slab = np.minimum(((t - t.min()) / max(t.max() - t.min(), 1e-300) * k).astype(int), k - 1)
    centres, radii = [], []
    for j in range(k):
        S = P[slab == j]
        if not len(S):
            continue
        x = 0.5 * (S.min(axis=0) + S.max(axis=0))
        centres.append(x)
        radii.append(float(np.sqrt(np.max(np.sum((S - x) ** 2, axis=1)))) + margin_m + 1e-9)
    return np.array(centres), np.array(radii)


def enclosing_capsule(V) -> tuple:
    """(a, b, r): a capsule (segment a-b, radius r) that contains the points V (k x 3), axis by PCA (module
    docstring). Every point is within r of the segment (to rounding: r is enlarged by 1e-9 m)."""
    V = np.asarray(V, float)
    c = V.mean(axis=0)
    if len(V) == 1 or np.allclose(V, c):
        return c, c, 1e-9
    u = np.linalg.svd(V - c, full_matrices=False)[2][0]
    t = (V - c) @ u
    d2 = np.sum((V - c - np.outer(t, u)) ** 2, axis=1)  # squared distance from the axis line
    r = math.sqrt(d2.max())
    w = np.sqrt(np.maximum(r * r - d2, 0.0))  # how far along the axis the point's cap reaches
    hi, lo = np.max(t - w), np.min(t + w)  # the ends pulled in while the caps still hold every point
    if lo > hi:  # the points fit in a sphere of radius r at one point of the axis... if that point holds them all
        mid = 0.5 * (lo + hi)
        lo = hi = mid
        r = math.sqrt(np.max(np.sum((V - c - mid * u) ** 2, axis=1)))
    return c + lo * u, c + hi * u, r + 1e-9


def sphere_chain(a, b, r, inflation_m=INFLATION_M) -> tuple:
    """(centres k x 3, radius R): the fewest spheres evenly spaced on the segment a-b (ends included) of one radius
    R = sqrt(r^2 + h^2 / 4) <= r + inflation_m whose union contains the capsule (a, b, r)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    L = float(np.linalg.norm(b - a))
    if L < 1e-12:
        return a[None], float(r)
    h_max = 2.0 * math.sqrt((r + inflation_m) ** 2 - r * r)
    k = int(math.ceil(L / h_max)) + 1
    h = L / (k - 1)
    return a + np.linspace(0.0, 1.0, k)[:, None] * (b - a), math.sqrt(r * r + h * h / 4.0)


@dataclass(frozen=True)
class Body:
    """The spheres that contain a robot geometry: centres (k x 3) in the frame of pinocchio joint `joint`, radii."""
    name: str
    joint: int
    centres: np.ndarray
    radii: np.ndarray


def bodies(check) -> dict:
    """name -> Body for every robot geometry (and the tool) of a CollisionCheck: a mesh's sphere cover of its
    surface points, a primitive's sphere chain of its capsule."""
    out = {}
    for obj in check.geometry.geometryObjects:
        if obj.name.startswith("obstacle:"):
            continue
        P, cap = _points(obj)
        if cap is None:
            C, R = sphere_cover(P, SURFACE_SPACING_M / math.sqrt(3.0))
        else:
            C, r = sphere_chain(*cap)
            R = np.full(len(C), r)
        out[obj.name] = Body(obj.name, int(obj.parentJoint), C, R)
    return out


class CellConstraints:
    """The smooth cell constraints of one design context (module docstring): conservative until ``loosen``.

    ``function``: CasADi Function g(q, x) -> n_g x 1 (q the chain's joints [rad], x the chain's parameters, used by
    the visibility rows); the constraint is g >= 0. ``names``: one per row ('a / b', 'a / obstacle:table',
    'visible: cone', ...). ``capsule_distances(q)``: per checked pair, the smallest sphere-pair distance minus
    radii [m] (the lower bound of coal's distance that the rows impose)."""

    def __init__(self, chain, constraints, world_base=None, softmin_m=SOFTMIN_M):
        self.chain = chain
        q = ca.SX.sym("q", chain.n_joints)
        x = ca.SX.sym("x", len(chain.params))
        rows, names, spheres = [], [], []  # rows: the visibility rows; spheres: every sphere pair's g_k
        self._pair_rows = []  # (pair name, row slice) for capsule_distances
        col = constraints.collision if constraints is not None else None
        vis = constraints.visibility if constraints is not None else None
        self.bodies = {}
        oMi = None  # the tree's placements, built once: collision and a link-mounted sensor share them
        if col is not None:
            self.bodies = bodies(col)
            oMi = placements(chain, q)
            world = {}  # body name -> list of world centres (3 x 1 SX)

            def centres(name):
                if name not in world:
                    B = self.bodies[name]
                    T = oMi[B.joint]
                    world[name] = [T[:3, :3] @ ca.DM(c) + T[:3, 3] for c in B.centres]
                return world[name]

            c = col.clearance_m
            obstacles = {f"obstacle:{o.name}": o for o in col.environment.obstacles}
            dist = []  # the plain sphere distances, for capsule_distances
            for a, b in col.pairs:
                first = len(dist)
                if b in obstacles:
                    o, B = obstacles[b], self.bodies[a]
                    for i, xc in enumerate(centres(a)):
                        g, d = _obstacle_row(o, xc, float(B.radii[i]), c)
                        spheres.append(g)
                        dist.append(d)
                else:
                    A, B = self.bodies[a], self.bodies[b]
                    for i, xa in enumerate(centres(a)):
                        for j, xb in enumerate(centres(b)):
                            s = float(A.radii[i] + B.radii[j]) + c
                            d2 = ca.sumsqr(xa - xb)
                            spheres.append((d2 - s * s) / (2 * s))
                            dist.append(ca.sqrt(d2) - float(A.radii[i] + B.radii[j]))
                names.append(f"{a} / {b}")
                self._pair_rows.append(((a, b), slice(first, len(dist))))
            self._dist = ca.Function("kc_cell_dist", [q], [ca.vertcat(*dist) if dist else ca.DM.zeros(0, 1)])
        if vis is not None:
            rows, n_vis = _visibility_rows(chain, vis, q, x, world_base, oMi)
            names += n_vis
        self.names = tuple(names)
        self.n = len(names)
        self._q, self._x, self._softmin_m = q, x, softmin_m
        self._spheres, self._vis = ca.vertcat(*spheres) if spheres else ca.DM.zeros(0, 1), rows
        self.sphere_function = ca.Function("kc_cell_spheres", [q], [self._spheres])  # every sphere pair's g_k
        self.n_spheres = len(spheres)
        self._build(np.zeros(self.n_spheres))
        self.lower = np.zeros(self.n)  # the rows' lower bounds: g >= lower (``loosen``; the NLP's: ``bound``)
        self._ref_min = np.full(self.n, np.inf)

    def _build(self, offsets):
        """The rows: per checked pair softmin_k(g_k - offset_k), then the visibility rows."""
        self.offsets = np.asarray(offsets, float)
        g = self._spheres - ca.DM(self.offsets)
        rows = [softmin(g[sl], self._softmin_m) for _, sl in self._pair_rows] + list(self._vis)
        self.function = ca.Function("kc_cell_g", [self._q, self._x], [ca.vertcat(*rows) if rows else
                                                                      ca.DM.zeros(0, 1)], ["q", "x"], ["g"])

    def loosen(self, Q_allowed, x):
        """Shift each sphere pair's g_k by the smallest value it takes over configurations the exact check allows
        (offset_k = min(0, min_i g_k(q_i)); the row is then softmin_k(g_k - offset_k)), then each row's bound likewise
        (lower = min(0, min_i row(q_i)): the soft minimum of several shifted g_k near 0 is below 0 by up to t log K, and
        visibility rows have no spheres): where spheres that enclose a link cannot follow it close to another body (a
        flat link base over the table, the forearm's elbow end beside the tool), g_k would forbid allowed poses, and
        even every pose (a pair that only joints it does not see could move apart). Per sphere pair, so that one coarse
        sphere does not loosen its link's others. Loosened rows are no longer conservative: the exact check and the
        repair catch what they let through (``loosened``: how many sphere pairs, by how much at most)."""
        Q_allowed = np.atleast_2d(np.asarray(Q_allowed, float))
        if self.n_spheres and len(Q_allowed):
            G = np.asarray(self.sphere_function.map(len(Q_allowed))(Q_allowed.T)).reshape(self.n_spheres, -1)
            self._build(np.minimum(0.0, G.min(axis=1)))
        if self.n and len(Q_allowed):
            self._ref_min = self.values(Q_allowed, x).min(axis=0)
            self.lower = np.minimum(0.0, self._ref_min)
        return self

    @property
    def bound(self) -> np.ndarray:
        """The NLP's lower bounds of the rows: ROW_MARGIN_M, or the smallest value of the row over the allowed
        reference poses when that is smaller (a row the chain's joints cannot change, such as a link over the table
        that only turns about the vertical, must stay satisfiable)."""
        return np.minimum(ROW_MARGIN_M, self._ref_min)

    @property
    def loosened(self) -> dict:
        return {"sphere_pairs": int(np.sum(self.offsets < 0)), "of": self.n_spheres,
                "largest_mm": float(-self.offsets.min() * 1e3) if self.n_spheres else 0.0}

    def values(self, Q, x) -> np.ndarray:
        """N x n_g constraint values at the configurations Q (rows >= 0: allowed by the approximation)."""
        Q = np.atleast_2d(np.asarray(Q, float))
        return np.asarray(self.function.map(len(Q))(Q.T, x)).T.reshape(len(Q), self.n)

    def capsule_distances(self, q) -> dict:
        """(a, b) -> the sphere chains' distance [m] at q (without the clearance): a lower bound of coal's."""
        d = np.asarray(self._dist(np.asarray(q, float))).ravel()
        return {pair: float(d[sl].min()) for pair, sl in self._pair_rows}


def softmin(g, t):
    """t log-sum-exp soft minimum of the entries of g: -t log sum_k exp(-g_k / t), between min g - t log(len g)
    and min g (a lower bound: a row softmin >= 0 implies every g_k >= 0), smooth; computed around min g so that no
    exp overflows (the min's own derivative cancels: the gradient is sum_k w_k grad g_k, w = softmax(-g / t))."""
    if g.numel() == 1:
        return g
    m = ca.mmin(g)
    return m - t * ca.log(ca.sum1(ca.exp(-(g - m) / t)))


def _obstacle_row(o, xc, R, c):
    """(g, distance) of a sphere (centre xc, radius R) against an obstacle (module docstring)."""
    if o.kind == "table":
        d = xc[2] - o.center[2] - R
        return d - c, d
    if o.kind == "sphere":
        s = R + o.radius + c
        d2 = ca.sumsqr(xc - ca.DM(o.center))
        return (d2 - s * s) / (2 * s), ca.sqrt(d2) - R - o.radius
    e, dd = BOX_SMOOTHING_M, BOX_SMOOTHING_M
    local = ca.DM(np.array(o.rotation)).T @ (xc - ca.DM(o.center))
    u = ca.sqrt(local ** 2 + dd * dd) - dd - ca.DM(np.asarray(o.size) / 2.0)
    s = (u + ca.sqrt(u ** 2 + e * e)) / 2
    d = ca.norm_2(s) - math.sqrt(3.0) * e / 2 - R
    return d - c, d


def _visibility_rows(chain, vis, q, x, world_base, oMi=None):
    s = vis.sensor
    Wb = ca.DM(np.asarray(vis._world_base if world_base is None else world_base, float))
    Tm = Wb @ chain.symbolic_fk(q, x)
    p = Tm[:3, 3]
    T = ca.DM(np.asarray(s.placement, float))
    if s.frame != "world":
        pm = chain.pin_model
        f = pm.getFrameId(s.frame)
        oMi = placements(chain, q) if oMi is None else oMi
        T = oMi[pm.frames[f].parentJoint] @ ca.DM(pm.frames[f].placement.homogeneous) @ T
    v = p - T[:3, 3]
    d2 = ca.sumsqr(v)
    vt = ca.sqrt(d2 + 1e-12)
    rows, names = [], []
    if s.d_min > 0:
        rows.append((d2 - s.d_min ** 2) / (2 * s.d_min))
        names.append("visible: nearer than the distance window")
    rows.append((s.d_max ** 2 - d2) / (2 * s.d_max))
    names.append("visible: farther than the distance window")
    if s.half_angle < math.pi:
        rows.append(ca.dot(T[:3, 2], v) - math.cos(s.half_angle) * vt)
        names.append("visible: outside the cone")
    if s.marker_normal is not None:
        n = Tm[:3, :3] @ ca.DM(np.asarray(s.marker_normal, float))
        rows.append(-ca.dot(n, v) - math.cos(s.max_view_angle) * vt)
        names.append("visible: viewing angle")
    return rows, names
