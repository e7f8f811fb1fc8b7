"""Parameters that vary: each selected constant of a chain becomes a polynomial in a per-row covariate (002 1.4.1).

    p_k(c) = p_k0 + sum_{d=1..D} a_{k,d} (c - c_ref)^d

c is a covariate of the measurement row: a column of the table (``temperature_C`` [degC = K for a slope],
``time_s`` [s], ``load_kg`` [kg], any other numeric column) or a joint of the chain (its commanded value [rad or m]:
a link that bends with the shoulder angle). Each coefficient is a parameter of its own, named
``<parameter>@<covariate>^<d>`` (``elbow_joint.z@temperature_C^1``) with unit ``<unit of p>/<unit of c>^d``
(m/K, rad/K, m/s, m/rad^2); its nominal value is 0, so at nominal the chain is the constant one.

c_ref is the mean of the covariate over the rows the model is built from, unless given (``COLUMN:GLOB:D:REF``).
Centring: with c_ref at the mean the column of a_{k,1} in the identification Jacobian, J_k (c - c_ref), is
orthogonal over the rows to the column J_k of p_k0 wherever J_k varies little with c, so p_k0 means "the value at
the data's mean covariate" and its standard error is not inflated by an extrapolation to c = 0 (a degC scale
starting 20 K below the data would correlate the two columns at ~0.99). Without a prior on p_k0 the fit does not
depend on c_ref (the polynomials of one degree span the same space), only the meaning of p_k0 and the conditioning
do; a prior on p_k0 holds the value at c_ref near nominal, so there c_ref moves the answer.

The gravity-compliance block of models.chain is a model of the same family: one constant (the joint's zero) made a
linear function of a per-row input (the gravity torque of the nominal model), with coefficient ``<joint>.k``.

Row arrays Q of a DriftChain hold the joints, then the covariates that are not joints, in ``covariate_columns``
order. Its per-row inputs (``inputs``) are those of its base chain (joints, then gravity torques), then each
covariate minus its c_ref: the references live in the inputs, not in the expression graph, so chains that differ
only in c_ref (cross-validation folds, data sets) share one built solver.
"""
from __future__ import annotations

import fnmatch
import re
from dataclasses import dataclass, replace

import casadi as ca
import numpy as np

from .chain import Chain
from .params import Param, ParamVector
from .skeleton import ChainError


class DriftError(ChainError):
    """A drift specification that does not fit the chain or the data (names the term, column or glob)."""


@dataclass(frozen=True)
class DriftTerm:
    """The parameters matching ``pattern`` (a glob over the chain's parameter names) as a polynomial of degree
    ``degree`` in the covariate ``column``, centred at ``ref`` (None: the mean over the rows)."""

    column: str
    pattern: str
    degree: int = 1
    ref: float | None = None

    def __post_init__(self):
        if not isinstance(self.degree, (int, np.integer)) or isinstance(self.degree, bool) or self.degree < 1:
            raise DriftError(f"--drift {self.text()}: the degree must be a whole number >= 1 (1: a value and a slope "
                             f"per parameter), got {self.degree!r}")
        if not self.column or not self.pattern:
            raise DriftError(f"--drift '{self.column}:{self.pattern}': expected COLUMN:GLOB[:DEGREE[:REF]]")

    def text(self) -> str:
        return f"{self.column}:{self.pattern}:{self.degree}" + ("" if self.ref is None else f":{self.ref:g}")


def parse_drift(spec) -> DriftTerm:
    """'COLUMN:GLOB[:DEGREE[:REF]]' (e.g. 'temperature_C:*.z', 'shoulder_lift_joint:elbow_joint.*:2'), or a
    DriftTerm, or a (column, glob[, degree[, ref]]) sequence."""
    if isinstance(spec, DriftTerm):
        return spec
    if isinstance(spec, (list, tuple)):
        parts = [str(v) for v in spec]
    else:
        parts = [s.strip() for s in str(spec).split(":")]
    if not 2 <= len(parts) <= 4 or not all(parts):
        raise DriftError(f"--drift '{spec}': expected COLUMN:GLOB[:DEGREE[:REF]], e.g. 'temperature_C:*.z' or "
                         f"'shoulder_lift_joint:elbow_joint.*:2'")
    try:
        degree = int(parts[2]) if len(parts) > 2 else 1
        if len(parts) > 2 and float(parts[2]) != degree:
            raise ValueError
    except ValueError:
        raise DriftError(f"--drift '{spec}': the degree '{parts[2]}' is not a whole number >= 1") from None
    try:
        ref = float(parts[3]) if len(parts) > 3 else None
    except ValueError:
        raise DriftError(f"--drift '{spec}': the reference value '{parts[3]}' is not a number") from None
    if ref is not None and not np.isfinite(ref):
        raise DriftError(f"--drift '{spec}': the reference value must be finite")
    return DriftTerm(parts[0], parts[1], degree, ref)


_UNIT_SUFFIX = {"C": "K", "K": "K", "degC": "K", "s": "s", "min": "min", "h": "h", "kg": "kg", "g": "g", "N": "N"}


def covariate_unit(chain, column: str) -> str:
    """Unit of a covariate: a joint's (rad, or m for a prismatic joint), else from the column's suffix (_C, _K:
    K, since a slope per degC is one per kelvin; _s, _min, _h, _kg, _N), else '(column)'."""
    if column in chain.joint_names:
        return "rad" if chain.skeleton.joints[chain.joint_names.index(column)].kind == "R" else "m"
    m = re.match(r"^.*_([A-Za-z]+)$", column)
    if m and m.group(1) in _UNIT_SUFFIX:
        return _UNIT_SUFFIX[m.group(1)]
    return f"({column})"


def covariate_columns(chain, terms) -> tuple:
    """The covariates of `terms` that are not joints of the chain: the table columns a DriftChain reads, in order."""
    out = []
    for t in map(parse_drift, terms):
        if t.column not in chain.joint_names and t.column not in out:
            out.append(t.column)
    return tuple(out)


def coefficient_name(param: str, column: str, d: int) -> str:
    return f"{param}@{column}^{d}"


class DriftChain(Chain):
    """A chain whose selected parameters are polynomials in per-row covariates (module docstring).

    ``base``: the constant chain; ``terms``: DriftTerms (or their 'COLUMN:GLOB[:D[:REF]]' texts); ``Q``: row arrays
    (joints, then ``covariate_columns``) to take the unset references from (their mean). ``params``: the base's,
    then the coefficients, term by term, parameter by parameter, degree by degree."""

    def __init__(self, base: Chain, terms, Q=None):
        if isinstance(base, DriftChain):
            raise DriftError("the chain already has a drift model: give every --drift term at once")
        terms = tuple(parse_drift(t) for t in terms)
        self.given_terms = terms  # as given: the references left unset are taken from Q (with_references)
        if not terms:
            raise DriftError("a drift model needs at least one COLUMN:GLOB[:DEGREE] term")
        self.__dict__.update({k: v for k, v in base.__dict__.items() if k not in ("_maps", "_fingerprint")})
        self.base = base
        self.covariate_columns = covariate_columns(base, terms)
        n, nb = base.n_joints, base.n_inputs
        resolved, self._terms, coefs, seen = [], [], [], {}
        self._centred = []  # (column of the row arrays, c_ref): one per-row input c - c_ref each
        for t in terms:
            col_q = (base.joint_names.index(t.column) if t.column in base.joint_names
                     else n + self.covariate_columns.index(t.column))
            ref = t.ref
            if ref is None:
                if Q is None:
                    raise DriftError(f"--drift {t.column}:{t.pattern}: no reference value and no rows to take the "
                                     f"mean of")
                Qa = np.atleast_2d(np.asarray(Q, float))
                if Qa.shape[1] != n + len(self.covariate_columns):
                    raise DriftError(f"drift rows have {Qa.shape[1]} columns; expected the {n} joints then the "
                                     f"covariate(s) {', '.join(self.covariate_columns) or '(none)'}")
                ref = float(np.mean(Qa[:, col_q]))
            t = replace(t, ref=ref)
            resolved.append(t)
            if (col_q, ref) not in self._centred:
                self._centred.append((col_q, ref))
            src = nb + self._centred.index((col_q, ref))
            hits = [p for p in base.params if fnmatch.fnmatchcase(p.name, t.pattern)]
            if not hits:
                some = ", ".join(base.params.names[6:12] + base.params.names[-2:])
                raise DriftError(f"--drift {t.column}:{t.pattern}: the glob '{t.pattern}' matches no parameter of "
                                 f"the model (e.g. {some}; {len(base.params)} in all)")
            cu = covariate_unit(base, t.column)
            for p in hits:
                idx = []
                for d in range(1, t.degree + 1):
                    name = coefficient_name(p.name, t.column, d)
                    if name in seen:
                        raise DriftError(f"--drift: '{name}' is given twice (terms {seen[name]} and {t.text()})")
                    seen[name] = t.text()
                    idx.append(len(base.params) + len(coefs))
                    coefs.append(Param(name, 0.0, f"{p.unit}/{cu}" + (f"^{d}" if d > 1 else ""), p.free))
                self._terms.append((base.params.index(p.name), src, tuple(idx)))
        self.terms = tuple(resolved)
        self.params = ParamVector(list(base.params) + coefs)
        self._build()

    @property
    def n_inputs(self) -> int:
        """Per-row inputs: the base chain's (joints, gravity torques), then each covariate centred, c - c_ref."""
        return self.base.n_inputs + len(self._centred)

    @property
    def n_covariates(self) -> int:
        return len(self.covariate_columns)

    def parameters_at(self, p, q):
        """The base chain's parameter vector at one row's inputs q (n_inputs): p_k0 + sum_d a_kd (c - c_ref)^d.
        Symbolic or numeric."""
        nb0 = len(self.base.params)
        pe = [p[i] for i in range(nb0)]
        for i, src, idx in self._terms:
            dc = q[src]  # the centred covariate, c - c_ref (an input: one built solver serves any c_ref)
            for d, ci in enumerate(idx, 1):
                pe[i] = pe[i] + p[ci] * dc ** d
        return ca.vertcat(*pe) if any(isinstance(v, (ca.SX, ca.MX)) for v in pe) else np.array(pe, float)

    def symbolic_fk(self, q, p, marker: int | None = None):
        nb = self.base.n_inputs
        qb = q[:nb] if isinstance(q, (ca.SX, ca.MX)) else ca.vertcat(*[q[i] for i in range(nb)])
        return self.base.symbolic_fk(qb, self.parameters_at(p, q), marker)

    def inputs(self, Q) -> np.ndarray:
        """Per-row inputs from rows Q (joints, then the covariate columns): the base chain's inputs of the joints
        (gravity torques appended), then each covariate minus its reference value."""
        Q = np.atleast_2d(np.asarray(Q, float))
        n, m = self.n_joints, self.n_covariates
        if Q.shape[1] != n + m:
            raise DriftError(f"{self.name} with a drift model: rows need {n + m} columns, the {n} joints then the "
                             f"covariate(s) {', '.join(self.covariate_columns)}; got {Q.shape[1]}"
                             if m else f"{self.name}: rows need the {n} joints, got {Q.shape[1]} columns")
        return np.hstack([self.base.inputs(Q[:, :n])] + [Q[:, [k]] - ref for k, ref in self._centred])

    def gravity_torques(self, Q) -> np.ndarray:
        return self.base.gravity_torques(np.atleast_2d(np.asarray(Q, float))[:, :self.n_joints])

    def with_references(self, Q) -> "DriftChain":
        """The same model with the references not given in the terms taken from the rows Q (their mean): a
        cross-validation fold's chain from its training rows only. Same expression graph (the references are
        inputs), so the same built solver."""
        return DriftChain(self.base, self.given_terms, Q)

    def with_structure(self, model: str) -> "DriftChain":
        return DriftChain(self.base.with_structure(model), self.terms)

    def with_joint_models(self, joint_models) -> "DriftChain":
        return DriftChain(self.base.with_joint_models(joint_models), self.terms)

    def record(self) -> list[dict]:
        """The terms as data (result.json): column, glob, degree, reference value, unit of the covariate."""
        return [{"column": t.column, "glob": t.pattern, "degree": t.degree, "ref": t.ref,
                 "covariate_unit": covariate_unit(self.base, t.column)} for t in self.terms]

    def __repr__(self):
        return (f"DriftChain({self.base!r}, {', '.join(t.text() for t in self.terms)}, "
                f"{len(self.params)} parameters)")


def with_drift(chain, terms, Q=None):
    """`chain` with the drift terms (DriftChain), or `chain` itself when there are none."""
    terms = tuple(terms or ())
    return DriftChain(chain, terms, Q) if terms else chain
