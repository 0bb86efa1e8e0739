"""A multi-class RBF SVM evaluated from explicit arrays, in numpy (no scikit-learn at runtime).

:class:`SvmDecision` reproduces scikit-learn's ``SVC(kernel="rbf", decision_function_shape=
"ovo")`` prediction, i.e. libsvm's one-vs-one vote, from the arrays :func:`arrays_from_sklearn`
extracts: support vectors grouped by class, the dual coefficients, intercepts, ``n_support`` and
``gamma``. The arrays use **libsvm's sign convention** (a positive pair decision votes for the
first class of the pair). scikit-learn negates ``dual_coef_`` and ``intercept_`` of a *binary*
SVC for its public attributes; :func:`arrays_from_sklearn` undoes that, so one code path serves
every number of classes.

For the pair of classes (i, j), i < j, in ``classes`` order (scikit-learn's sorted
``classes_``), with ``K(x, s) = exp(-gamma |x - s|^2)``:

    d_ij(x) = sum_{s in SV_i} dual[j-1, s] K(x, s) + sum_{s in SV_j} dual[i, s] K(x, s) + b_ij

``d_ij > 0`` votes for i, otherwise for j; the class with most votes wins, ties to the lowest
index (libsvm's first maximum). An optional standardization ``(x - mean) / scale`` is applied
first, so a ``StandardScaler`` + ``SVC`` pipeline fits in one object.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


def arrays_from_sklearn(svc: Any) -> dict[str, np.ndarray]:
    """The arrays of a fitted ``sklearn.svm.SVC`` (RBF kernel), in libsvm's sign convention."""
    if svc.kernel != "rbf":
        raise ValueError(f"only the RBF kernel is supported, got {svc.kernel!r}")
    dual = np.asarray(svc.dual_coef_, dtype=np.float64)
    intercept = np.asarray(svc.intercept_, dtype=np.float64)
    if len(svc.classes_) == 2:
        # scikit-learn flips the binary model's signs for its public attributes (so that a
        # positive decision means classes_[1]); libsvm's vote needs the original ones.
        dual, intercept = -dual, -intercept
    return {
        "support_vectors": np.asarray(svc.support_vectors_, dtype=np.float64),
        "dual_coef": dual,
        "intercept": intercept,
        "n_support": np.asarray(svc.n_support_, dtype=np.int64),
        "gamma": np.asarray(float(svc._gamma), dtype=np.float64),
        "classes": np.asarray(svc.classes_),
    }


@dataclass
class SvmDecision:
    """One-vs-one RBF SVM prediction from explicit arrays (see the module docstring).

    Attributes:
        support_vectors: (S, D) support vectors, grouped by class in ``classes`` order.
        dual_coef: (n_classes - 1, S) dual coefficients (libsvm convention).
        intercept: (n_classes (n_classes - 1) / 2,) pair intercepts, pairs in (0,1), (0,2), ...,
            (1,2), ... order.
        n_support: (n_classes,) support vectors per class.
        gamma: RBF kernel width.
        classes: (n_classes,) class labels the votes map to.
        mean, scale: optional (D,) standardization applied before the kernel.
    """

    support_vectors: FloatArray
    dual_coef: FloatArray
    intercept: FloatArray
    n_support: IntArray
    gamma: float
    classes: np.ndarray
    mean: FloatArray | None = None
    scale: FloatArray | None = None
    _pairs: list[tuple[int, int]] = field(init=False, repr=False)
    _sv_sq: FloatArray = field(init=False, repr=False)
    _coef_pairs: FloatArray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.support_vectors = np.ascontiguousarray(self.support_vectors, dtype=np.float64)
        self.dual_coef = np.asarray(self.dual_coef, dtype=np.float64)
        self.intercept = np.asarray(self.intercept, dtype=np.float64).reshape(-1)
        self.n_support = np.asarray(self.n_support, dtype=np.int64).reshape(-1)
        self.gamma = float(self.gamma)
        self.classes = np.asarray(self.classes)
        n_cls = len(self.classes)
        s, _ = self.support_vectors.shape
        if n_cls < 2 or self.n_support.shape != (n_cls,) or int(self.n_support.sum()) != s:
            raise ValueError("n_support must give the support vectors of each of >= 2 classes")
        if self.dual_coef.shape != (n_cls - 1, s):
            raise ValueError(f"dual_coef must be ({n_cls - 1}, {s}), got {self.dual_coef.shape}")
        if self.intercept.shape != (n_cls * (n_cls - 1) // 2,):
            raise ValueError("one intercept per pair of classes expected")
        if self.mean is not None:
            self.mean = np.asarray(self.mean, dtype=np.float64)
            self.scale = np.asarray(
                np.ones_like(self.mean) if self.scale is None else self.scale, dtype=np.float64
            )
            # One entry per feature, exactly: a (D, 1) mean would broadcast one vector into a
            # (D, D) batch and "predict" something for it instead of failing.
            d = self.support_vectors.shape[1]
            for name, v in (("mean", self.mean), ("scale", self.scale)):
                if v.shape != (d,):
                    raise ValueError(
                        f"standardization {name} must have shape ({d},) (one entry per feature), "
                        f"got {v.shape}"
                    )
        self._pairs = [(i, j) for i in range(n_cls) for j in range(i + 1, n_cls)]
        self._sv_sq = np.einsum("sd,sd->s", self.support_vectors, self.support_vectors)
        # One coefficient row per pair, zero outside the pair's two classes: the pair decisions
        # become a single (pairs, S) @ (S,) product per frame instead of a Python loop.
        start = np.concatenate([[0], np.cumsum(self.n_support)])
        coef = np.zeros((len(self._pairs), s))
        for p, (i, j) in enumerate(self._pairs):
            si, sj = slice(start[i], start[i + 1]), slice(start[j], start[j + 1])
            coef[p, si] = self.dual_coef[j - 1, si]
            coef[p, sj] = self.dual_coef[i, sj]
        self._coef_pairs = coef

    @classmethod
    def from_sklearn(
        cls, svc: Any, mean: FloatArray | None = None, scale: FloatArray | None = None
    ) -> SvmDecision:
        """From a fitted ``sklearn.svm.SVC`` (and optionally a scaler's mean and scale)."""
        a = arrays_from_sklearn(svc)
        return cls(
            support_vectors=a["support_vectors"],
            dual_coef=a["dual_coef"],
            intercept=a["intercept"],
            n_support=a["n_support"],
            gamma=float(a["gamma"]),
            classes=a["classes"],
            mean=mean,
            scale=scale,
        )

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The defining arrays (the inverse of the constructor's arguments)."""
        out: dict[str, np.ndarray] = {
            "support_vectors": self.support_vectors,
            "dual_coef": self.dual_coef,
            "intercept": self.intercept,
            "n_support": self.n_support,
            "gamma": np.asarray(self.gamma),
            "classes": self.classes,
        }
        if self.mean is not None and self.scale is not None:
            out["mean"] = self.mean
            out["scale"] = self.scale
        return out

    @property
    def num_features(self) -> int:
        return int(self.support_vectors.shape[1])

    def decision_function(self, x: FloatArray) -> FloatArray:
        """Pair decisions (T, pairs) for features (T, D), or (pairs,) for one (D,) vector."""
        x = np.asarray(x, dtype=np.float64)
        single = x.ndim == 1
        xs = np.atleast_2d(x)
        if self.mean is not None and self.scale is not None:
            xs = (xs - self.mean) / self.scale
        # |x - s|^2 = |x|^2 + |s|^2 - 2 x.s (clamped: rounding can make it slightly negative)
        d2 = np.einsum("td,td->t", xs, xs)[:, None] + self._sv_sq[None, :]
        d2 -= 2.0 * (xs @ self.support_vectors.T)
        np.maximum(d2, 0.0, out=d2)
        k = np.exp(-self.gamma * d2)
        dec = k @ self._coef_pairs.T + self.intercept[None, :]
        return dec[0] if single else dec

    def predict_index(self, x: FloatArray) -> IntArray:
        """Winning class index (into ``classes``) per row of ``x`` (T, D) -> (T,)."""
        return self.vote_index(np.atleast_2d(self.decision_function(x)))

    def vote_index(self, dec: FloatArray) -> IntArray:
        """Winning class index (into ``classes``) of pair decisions ``dec`` (T, pairs), as
        :meth:`decision_function` gives them (or shifted: a caller's own intercepts)."""
        n_cls = len(self.classes)
        votes = np.zeros((dec.shape[0], n_cls), dtype=np.int64)
        for p, (i, j) in enumerate(self._pairs):
            pos = dec[:, p] > 0.0
            votes[:, i] += pos
            votes[:, j] += ~pos
        return np.argmax(votes, axis=1).astype(np.int64)  # first maximum, as libsvm

    def predict(self, x: FloatArray) -> np.ndarray:
        """Class labels for features (T, D) -> (T,), or a scalar label for one (D,) vector."""
        x = np.asarray(x, dtype=np.float64)
        idx = self.predict_index(np.atleast_2d(x))
        labels = self.classes[idx]
        return labels[0] if x.ndim == 1 else labels
