"""A user's problem, defined outside kinecal: calibration from distances only (a ballbar, or a laser tracker that
reports the distance between two tool positions).

Each row holds two joint configurations q_a, q_b and the measured distance d [m] between the tool points there:

    r = (|p(q_a, x) - p(q_b, x)| - d) / sigma            (one component per row, metres / sd)

Distances do not see the base frame (they are invariant to a rigid motion of the world) nor the tool's rotation:
the identifiability check of the solver fixes what the data cannot determine.
Data table (CSV/Parquet, units as for `kinecal calibrate`): one column per joint with suffix `_a` and one with
suffix `_b` (e.g. `elbow_joint_a`), and `distance` [m].
"""
import casadi as ca
import numpy as np

from kinecal.problems import DataError, LeastSquaresProblem, register, register_example


def _residual(chain):
    n, npar = chain.n_joints, len(chain.params)
    x, q, y, w = ca.SX.sym("x", npar), ca.SX.sym("q", 2 * n), ca.SX.sym("y", 1), ca.SX.sym("w", 1)
    pa = chain.symbolic_fk(q[:n], x)[:3, 3]
    pb = chain.symbolic_fk(q[n:], x)[:3, 3]
    d = pa - pb
    r = (ca.sqrt(ca.dot(d, d)) - y) * w
    return ca.Function("ballbar_residual", [x, q, y, w], [r], ["x", "q", "y", "w"], ["r"])


@register("ballbar_distance")
def ballbar_distance(chain, data, options=None) -> LeastSquaresProblem:
    """Calibration from distances between two tool positions (ballbar, laser tracker), base frame unobserved."""
    opts = {"sigma_m": 1e-5, **(options or {})}
    names = chain.joint_names
    if isinstance(data, dict):
        Qa, Qb, d = (np.atleast_2d(np.asarray(data[k], float)) for k in ("q_a", "q_b", "distance"))
        d = d.reshape(-1)
    else:
        cols = [f"{j}_a" for j in names] + [f"{j}_b" for j in names] + ["distance"]
        missing = [c for c in cols if c not in data.columns]
        if missing:
            raise DataError(f"ballbar table: missing column(s) {', '.join(missing)}")
        Qa, Qb = data[cols[:len(names)]].to_numpy(float), data[cols[len(names):-1]].to_numpy(float)
        d = data["distance"].to_numpy(float)
    if not np.all(np.isfinite(np.column_stack([Qa, Qb, d]))):
        raise DataError("ballbar data: NaN or infinite value")
    pv = chain.params
    return LeastSquaresProblem(
        name="ballbar_distance", x_names=pv.names, units=pv.units, x0=pv.nominal,
        free=np.array([not n.startswith("base.") and n not in ("tool.rx", "tool.ry", "tool.rz") for n in pv.names]),
        residual=_residual(chain), q=np.hstack([Qa, Qb]), y=d[:, None], w=np.full((len(d), 1), 1 / opts["sigma_m"]),
        residual_names=("distance",), info={"chain": chain.name, "model": chain.model})


def simulate_pairs(chain, truth, n, rng, sigma_m=1e-5):
    """n random configuration pairs and their noisy measured distances at parameters `truth`."""
    from kinecal.problems import simulate

    Qa, Qb = simulate.random_configurations(chain, n, rng), simulate.random_configurations(chain, n, rng)
    d = np.linalg.norm(chain.points_many(Qa, truth)[:, 0] - chain.points_many(Qb, truth)[:, 0], axis=1)
    return {"q_a": Qa, "q_b": Qb, "distance": d + rng.normal(0, sigma_m, n)}


@register_example("ballbar_distance")
def _example():
    from kinecal.models import load_robot
    from kinecal.problems import simulate

    chain = load_robot("ur5", model="dh")
    rng = np.random.default_rng(0)
    truth = simulate.perturbed_parameters(chain, 1e-3, np.radians(0.1), rng)
    return ballbar_distance(chain, simulate_pairs(chain, truth, 60, rng))
