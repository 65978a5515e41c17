"""The fits of a sensor calibration, pure numpy: magnetometer ellipsoid, accelerometer, stillness.

Each sensor reads, in its own frame,

    mag = S m + h            soft iron S (symmetric, near I), hard iron h, |m| = field strength F
    acc = A f + o            scale A, offset o, |f| = g at rest
    gyr = w + b              offset b

and the calibration inverts it: ``m = W (mag - h)`` with ``W = S^-1``, ``f = M (acc - o)``,
``w = gyr - b``. A fit reports its RMS residual and the coverage of the sphere its samples
give; ``refused`` says why it must not be used (empty when it may).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GRAVITY = 9.81  # m/s^2
COVERAGE_CELLS = 64  # equal-area cells of the sphere (a Fibonacci lattice)
CELL_SAMPLES = 2  # samples a cell needs to count as covered
MAG_COVERAGE_MIN = 0.6  # share of the cells a magnetometer fit needs
MAG_RESIDUAL_MAX = 0.04  # RMS residual, in units of the field (2 uT at 50 uT)
MAG_SAMPLES_MIN = 200
ACC_ORIENTATIONS_MIN = 6  # distinct still orientations an accelerometer fit needs
ACC_DISTINCT_DEG = 25.0  # deg between still orientations to count as distinct
ACC_AXIS_REACH = 0.5  # each axis must have pointed this far (in g) both up and down
ACC_RESIDUAL_MAX = 0.05  # m/s^2, RMS residual
STILL_WINDOW_S = 0.4  # s, window of the stillness test
STILL_GYR_STD = 0.02  # rad/s, largest gyroscope spread of a still window (its offset does not matter)
STILL_ACC_STD = 0.08  # m/s^2, largest accelerometer spread of a still window


def fibonacci_sphere(count: int = COVERAGE_CELLS) -> np.ndarray:
    """``count`` nearly evenly spread unit vectors (count, 3): the centres of the coverage cells."""
    k = np.arange(count) + 0.5
    z = 1.0 - 2.0 * k / count
    azimuth = np.pi * (1.0 + 5.0**0.5) * k
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(azimuth), r * np.sin(azimuth), z], axis=1)


CELLS = fibonacci_sphere()


def cell_counts(directions: np.ndarray, cells: np.ndarray = CELLS) -> np.ndarray:
    """Samples per coverage cell (len(cells),): each direction (n, 3) falls in the nearest cell."""
    if len(directions) == 0:
        return np.zeros(len(cells), dtype=int)
    d = np.asarray(directions, dtype=float)
    # the dot products without BLAS (whose threads cost more than this small product on a busy machine)
    nearest = np.argmax(d[:, 0:1] * cells[:, 0] + d[:, 1:2] * cells[:, 1] + d[:, 2:3] * cells[:, 2], axis=1)
    return np.bincount(nearest, minlength=len(cells))


def coverage(directions: np.ndarray) -> float:
    """Share (0..1) of the sphere's cells that the unit ``directions`` (n, 3) visit."""
    return float(np.mean(cell_counts(directions) >= CELL_SAMPLES))


def sphere_fit(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre and radius of the sphere that best fits ``points`` (n, 3), as sphere_centre."""
    points = np.asarray(points, dtype=float)
    centre = sphere_centre(points)
    return centre, float(np.sqrt(np.mean(np.sum((points - centre) ** 2, axis=1))))


def sphere_centre(points: np.ndarray) -> np.ndarray:
    """Centre of the sphere that best fits ``points`` (n, 3), linear least squares (Kasa's fit).

    |x|^2 = 2 c.x + (r^2 - |c|^2) is linear in c and the constant. Coarse (soft iron ignored) and
    robust: the live coverage display takes its directions from this centre. Degenerate data (a
    circle) give the minimum-norm solution, in the circle's plane.
    """
    points = np.asarray(points, dtype=float)
    mean = points.mean(axis=0)
    y = points - mean
    design = np.column_stack([2.0 * y, np.ones(len(y))])
    solution = np.linalg.lstsq(design, np.sum(y * y, axis=1), rcond=1e-6)[0]
    return mean + solution[:3]


@dataclass(frozen=True)
class MagnetometerFit:
    """Hard iron h (uT) and correction W (W = S^-1): the field is W (mag - h), of norm ``field_ut``."""

    hard_iron: np.ndarray  # (3,) uT
    correction: np.ndarray  # (3, 3) symmetric
    field_ut: float  # uT, the norm the corrected samples are fitted to
    radius_ut: float  # uT, the fitted ellipsoid's own size (geometric mean of its semi-axes)
    residual_ut: float  # uT, RMS of |W (mag - h)| - field_ut
    coverage: float  # share of the sphere covered by the corrected directions
    samples: int
    refused: str = ""  # why the fit must not be used; "" when it may

    @property
    def soft_iron(self) -> np.ndarray:
        """S = W^-1, the distortion the fit found."""
        return np.linalg.inv(self.correction)


def fit_ellipsoid(mag: np.ndarray, field_ut: float | None = None) -> MagnetometerFit:
    """Fit hard and soft iron to magnetometer samples ``mag`` (n, 3) turned through many orientations.

    Two steps, after Vasconcelos, Elkaim, Silvestre, Oliveira and Cardeira, "Geometric Approach
    to Strapdown Magnetometer Calibration in Sensor Frame" (IEEE Trans. Aerospace and Electronic
    Systems 47(2), 2011): an algebraic fit of the quadric x^T A x + 2 b^T x + c = 0 (the smallest
    right singular vector of the design matrix of the normalised samples, the total least
    squares of the algebraic distance, cf. Gander, Golub and Strebel, "Least-squares fitting of
    circles and ellipses", BIT 34, 1994), converted to a centre and a shape; then Gauss-Newton on
    the geometric residuals r_i = |W (x_i - h)| - F over h and the six entries of a symmetric W,
    the least squares with the field strength as the constraint. ``field_ut`` is F (the local
    field, e.g. from the World Magnetic Model); None takes the ellipsoid's own size, which
    leaves W's overall scale (irrelevant to a filter that normalises the field) to the data.
    Refused, with the reason, when the samples cover too little of the sphere, do not make an
    ellipsoid, or leave a residual above MAG_RESIDUAL_MAX of the field.
    """
    mag = np.asarray(mag, dtype=float).reshape(-1, 3)
    mag = mag[np.isfinite(mag).all(axis=1)]
    count = len(mag)
    nothing = MagnetometerFit(np.zeros(3), np.eye(3), float(field_ut or 0.0), 0.0, float("nan"), 0.0, count)
    if count < MAG_SAMPLES_MIN:
        return _refuse(nothing, f"only {count} magnetometer samples (needs {MAG_SAMPLES_MIN}): turn the sensor longer")
    rough_coverage = coverage(_directions(mag, sphere_centre(mag)))
    if rough_coverage < MAG_COVERAGE_MIN:
        return _refuse(nothing, _coverage_reason(rough_coverage), coverage=rough_coverage)
    algebraic = _algebraic_ellipsoid(mag)
    if algebraic is None:
        return _refuse(nothing, "the samples do not lie on an ellipsoid (turned about one axis only, or a "
                                "disturbance moved with the sensor)", coverage=rough_coverage)
    hard_iron, shape = algebraic  # (x - h)^T shape (x - h) = 1
    radius = float(np.prod(np.linalg.eigvalsh(shape)) ** (-1.0 / 6.0))
    field = radius if field_ut is None else float(field_ut)
    correction = field * _symmetric_sqrt(shape)
    hard_iron, correction, conditioning = _refine(mag, hard_iron, correction, field)
    corrected = (mag - hard_iron) @ correction.T
    residual = float(np.sqrt(np.mean((np.linalg.norm(corrected, axis=1) - field) ** 2)))
    radius = float(field / np.prod(np.linalg.eigvalsh(correction)) ** (1.0 / 3.0))
    covered = coverage(corrected / np.linalg.norm(corrected, axis=1, keepdims=True))
    fit = MagnetometerFit(hard_iron, correction, field, radius, residual, covered, count)
    if covered < MAG_COVERAGE_MIN:
        return _refuse(fit, _coverage_reason(covered))
    if conditioning > 1e6:
        return _refuse(fit, "the fit is poorly determined by these samples: turn the sensor through more orientations")
    if residual > MAG_RESIDUAL_MAX * field:
        return _refuse(fit, f"residual {residual:.2f} uT is above {MAG_RESIDUAL_MAX * field:.2f} uT: the field changed "
                            "while turning (metal or a magnet nearby?); turn the sensor away from it")
    return fit


def _refuse(fit: MagnetometerFit, reason: str, **changes) -> MagnetometerFit:
    import dataclasses

    return dataclasses.replace(fit, refused=reason, **changes)


def _coverage_reason(covered: float) -> str:
    return (f"covers {100 * covered:.0f} % of the sphere (needs {100 * MAG_COVERAGE_MIN:.0f} %): "
            "turn the sensor through all orientations, not about one axis only")


def _directions(points: np.ndarray, centre: np.ndarray) -> np.ndarray:
    d = points - centre
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    return d / np.where(norm > 0, norm, 1.0)


def _algebraic_ellipsoid(points: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Centre h and shape matrix P ((x - h)^T P (x - h) = 1) of the algebraic quadric fit, or None."""
    mean = points.mean(axis=0)
    scale = float(np.sqrt(np.mean(np.sum((points - mean) ** 2, axis=1))))
    y = (points - mean) / scale  # normalised: the design matrix is well scaled
    x1, x2, x3 = y.T
    design = np.column_stack([x1 * x1, x2 * x2, x3 * x3, 2 * x1 * x2, 2 * x1 * x3, 2 * x2 * x3,
                              2 * x1, 2 * x2, 2 * x3, np.ones(len(y))])
    # min |D v| subject to |v| = 1: the right singular vector of the smallest singular value
    _, singular, vt = np.linalg.svd(design, full_matrices=False)
    if singular[-2] < 10.0 * singular[-1] and singular[-2] < 1e-3 * singular[0]:
        return None  # a second solution as good as the first: the data fix no unique quadric
    v = vt[-1]
    a = np.array([[v[0], v[3], v[4]], [v[3], v[1], v[5]], [v[4], v[5], v[2]]])
    b, c = v[6:9], v[9]
    if np.trace(a) < 0:
        a, b, c = -a, -b, -c
    if np.linalg.eigvalsh(a)[0] <= 0:
        return None  # a hyperboloid or a cylinder, not an ellipsoid
    centre = -np.linalg.solve(a, b)  # the quadric's gradient 2 (A y + b) vanishes at its centre
    k = float(centre @ a @ centre - c)  # (y - y0)^T A (y - y0) = y0^T A y0 - c
    if k <= 0:
        return None
    return mean + scale * centre, a / (k * scale * scale)


def _symmetric_sqrt(matrix: np.ndarray) -> np.ndarray:
    values, vectors = np.linalg.eigh(matrix)
    return (vectors * np.sqrt(np.maximum(values, 0.0))) @ vectors.T


_UPPER = [(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)]


def _refine(points: np.ndarray, hard_iron: np.ndarray, correction: np.ndarray, field: float,
            iterations: int = 20) -> tuple[np.ndarray, np.ndarray, float]:
    """Gauss-Newton on r_i = |W (x_i - h)| - F; returns h, W and the condition number of the Jacobian."""
    h = hard_iron.copy()
    w = correction.copy()
    conditioning = np.inf
    for _ in range(iterations):
        d = points - h  # (n, 3)
        z = d @ w.T  # W d
        norm = np.linalg.norm(z, axis=1)
        n = z / norm[:, None]
        residual = norm - field
        jacobian = np.empty((len(points), 9))
        jacobian[:, :3] = -(n @ w)  # dr/dh = -n^T W
        for column, (j, k) in enumerate(_UPPER):
            # dr/dW_jk = n_j d_k + n_k d_j (W symmetric: W_jk and W_kj move together)
            jacobian[:, 3 + column] = n[:, j] * d[:, k] + (n[:, k] * d[:, j] if j != k else 0.0)
        step, *_, singular = np.linalg.lstsq(jacobian, -residual, rcond=None)
        conditioning = float(singular[0] / singular[-1]) if singular[-1] > 0 else np.inf
        h = h + step[:3]
        for column, (j, k) in enumerate(_UPPER):
            w[j, k] += step[3 + column]
            if j != k:
                w[k, j] = w[j, k]
        if np.max(np.abs(step[:3])) < 1e-9 * field and np.max(np.abs(step[3:])) < 1e-12:
            break
    return h, w, conditioning


# ---- stillness, gyroscope and accelerometer ----


def still_mask(gyr: np.ndarray, acc: np.ndarray, rate_hz: float) -> np.ndarray:
    """True for samples (n,) inside a still stretch: in a calm window of STILL_WINDOW_S.

    Calm is judged by the spread of the gyroscope and the accelerometer, never their level, so an
    uncalibrated offset does not hide a still sensor.
    """
    gyr = np.asarray(gyr, dtype=float)
    acc = np.asarray(acc, dtype=float)
    count = len(gyr)
    window = max(2, int(round(STILL_WINDOW_S * rate_hz)))
    if count < window:
        return np.zeros(count, dtype=bool)
    # calm[j]: the window of samples j .. j + window - 1 is calm
    calm = (_moving_std(gyr, window) < STILL_GYR_STD) & (_moving_std(acc, window) < STILL_ACC_STD)
    # a sample is still when a calm window contains it: calm[j] for some j in (i - window, i]
    calm_count = np.concatenate([[0], np.cumsum(calm)])
    index = np.arange(count)
    starts = np.clip(index - window + 1, 0, len(calm))
    ends = np.clip(index + 1, 0, len(calm))
    return calm_count[ends] - calm_count[starts] > 0


def _moving_std(values: np.ndarray, window: int) -> np.ndarray:
    """Largest per-axis standard deviation of each full window (n - window + 1,)."""
    total = np.cumsum(np.vstack([np.zeros((1, 3)), values]), axis=0)
    squares = np.cumsum(np.vstack([np.zeros((1, 3)), values * values]), axis=0)
    mean = (total[window:] - total[:-window]) / window
    variance = (squares[window:] - squares[:-window]) / window - mean * mean
    return np.sqrt(np.maximum(variance, 0.0)).max(axis=1)


def still_runs(mask: np.ndarray, min_samples: int) -> list[tuple[int, int]]:
    """[start, end) index pairs of the runs of True in ``mask`` at least ``min_samples`` long."""
    mask = np.asarray(mask, dtype=bool)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2]) if b - a >= min_samples]


@dataclass(frozen=True)
class AccelerometerFit:
    """Offset o (m/s^2) and correction M: the specific force is M (acc - o)."""

    offset: np.ndarray  # (3,) m/s^2
    correction: np.ndarray  # (3, 3), diagonal
    residual: float  # m/s^2, RMS of |M (a_k - o)| - g over the still orientations
    orientations: int  # distinct still orientations used
    refused: str = ""


def distinct_orientations(means: np.ndarray) -> np.ndarray:
    """Indices of still means (k, 3) whose directions differ by ACC_DISTINCT_DEG from those kept before."""
    kept: list[int] = []
    directions = means / np.linalg.norm(means, axis=1, keepdims=True)
    limit = np.cos(np.radians(ACC_DISTINCT_DEG))
    for index, direction in enumerate(directions):
        if all(direction @ directions[other] < limit for other in kept):
            kept.append(index)
    return np.array(kept, dtype=int)


def accelerometer_shortfall(means: np.ndarray, gravity: float = GRAVITY) -> str:
    """What the still means (k, 3) lack for an accelerometer fit, as advice; "" when nothing."""
    means = np.asarray(means, dtype=float).reshape(-1, 3)
    if len(means) == 0:
        return (f"no still orientation held: hold the sensor still for a second in each of "
                f"{ACC_ORIENTATIONS_MIN} orientations")
    distinct = means[distinct_orientations(means)]
    if len(distinct) < ACC_ORIENTATIONS_MIN:
        return (f"{len(distinct)} distinct still orientations (needs {ACC_ORIENTATIONS_MIN}): hold the sensor "
                "still for a second in more orientations")
    reach = distinct / gravity
    for axis, name in enumerate("xyz"):
        if reach[:, axis].max() < ACC_AXIS_REACH or reach[:, axis].min() > -ACC_AXIS_REACH:
            return (f"the {name} axis was not held both up and down: hold the sensor still with its {name} axis "
                    "pointing up, then down")
    return ""


def fit_accelerometer(means: np.ndarray, gravity: float = GRAVITY) -> AccelerometerFit:
    """Offset and per-axis scale from the mean specific force of still stretches (k, 3) in several orientations.

    At rest |M (a_k - o)| = g for every orientation k: Gauss-Newton on r_k = |M (a_k - o)| - g over
    the three offsets and the three diagonal entries of M (the six-position calibration of a
    triaxial accelerometer in its least-squares form, without knowing the orientations; see e.g.
    Skog and Haendel, "Calibration of a MEMS inertial measurement unit", XVII IMEKO World
    Congress, 2006). Refused when fewer than ACC_ORIENTATIONS_MIN distinct orientations were held
    or an axis never pointed both up and down.
    """
    means = np.asarray(means, dtype=float).reshape(-1, 3)
    distinct = means[distinct_orientations(means)] if len(means) else means
    nothing = AccelerometerFit(np.zeros(3), np.eye(3), float("nan"), len(distinct))
    shortfall = accelerometer_shortfall(means, gravity)
    if shortfall:
        return _refuse_acc(nothing, shortfall)
    offset = np.zeros(3)
    gains = np.ones(3)
    for _ in range(20):
        d = distinct - offset
        f = d * gains
        norm = np.linalg.norm(f, axis=1)
        n = f / norm[:, None]
        residual = norm - gravity
        jacobian = np.hstack([-(n * gains), n * d])  # dr/do = -n_j m_j, dr/dm_j = n_j d_j
        step = np.linalg.lstsq(jacobian, -residual, rcond=None)[0]
        offset, gains = offset + step[:3], gains + step[3:]
        if np.max(np.abs(step)) < 1e-12:
            break
    f = (distinct - offset) * gains
    rms = float(np.sqrt(np.mean((np.linalg.norm(f, axis=1) - gravity) ** 2)))
    fit = AccelerometerFit(offset, np.diag(gains), rms, len(distinct))
    if rms > ACC_RESIDUAL_MAX:
        return _refuse_acc(fit, f"residual {rms:.3f} m/s^2 is above {ACC_RESIDUAL_MAX} m/s^2: the sensor moved "
                                "during the still moments")
    return fit


def _refuse_acc(fit: AccelerometerFit, reason: str) -> AccelerometerFit:
    import dataclasses

    return dataclasses.replace(fit, refused=reason)
